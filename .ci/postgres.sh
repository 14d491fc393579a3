#!/usr/bin/env bash
# Start a throw-away PostgreSQL on loopback for the study storage test and print its URL.
# Installs Debian's `postgresql` when no server binary is present. Prints nothing (and the
# Postgres test skips) when no server can be had.
set -uo pipefail
log() { echo "postgres: $*" >&2; }
if ! ls /usr/lib/postgresql/*/bin/postgres >/dev/null 2>&1; then
    log "installing Debian's postgresql"
    if [ "$(id -u)" = 0 ]; then
        apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >&2 \
            || { log "apt-get install postgresql failed"; exit 0; }
    else
        log "not root and no server installed"; exit 0
    fi
fi
bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)
dir=$(mktemp -d /tmp/snnstudy-pg.XXXXXX)
port=55432
while (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; do port=$((port + 1)); done  # first free port
pw="ci-$(od -An -N6 -tx1 /dev/urandom | tr -d ' \n')"
as_owner=()
if [ "$(id -u)" = 0 ]; then   # the server refuses to run as root
    id postgres >/dev/null 2>&1 || useradd --system --no-create-home postgres
    chown postgres "$dir"
    as_owner=(runuser -u postgres --)
fi
printf '%s\n' "$pw" > "$dir/pw" && chmod 644 "$dir/pw"
"${as_owner[@]}" "$bin/initdb" -D "$dir/data" -U snnstudy --auth=scram-sha-256 --pwfile="$dir/pw" >"$dir/initdb.log" 2>&1 \
    || { log "initdb failed: $(tail -3 "$dir/initdb.log")"; exit 0; }
rm -f "$dir/pw"
"${as_owner[@]}" "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w \
    -o "-p $port -k $dir -c listen_addresses=127.0.0.1" start >&2 \
    || { log "server did not start: $(tail -3 "$dir/server.log")"; exit 0; }
PGPASSWORD="$pw" "$bin/createdb" -h 127.0.0.1 -p "$port" -U snnstudy snnstudy >&2 \
    || { log "createdb failed"; exit 0; }
log "running in $dir on 127.0.0.1:$port"
echo "postgresql+psycopg2://snnstudy:$pw@127.0.0.1:$port/snnstudy"
