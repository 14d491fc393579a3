#!/usr/bin/env bash
# A throw-away venv holding Lava's own netx reader (lava-nc 0.10.0 + lava-dl 0.6.0), so that
# tests/test_netx.py can load our .net exports with it. Both are pure-Python wheels pinned to
# Python < 3.10/3.11 and torch < 2.4; they are installed without those pins (--no-deps
# --ignore-requires-python) beside the libraries the reader imports. Nothing of Lava is edited:
# the test's reader script works around one Python 3.11 dataclass check at import time.
# Prints the venv's python on success; prints nothing (exit 0) when a download fails, and the
# test then skips with its reason.
set -uo pipefail
venv="${1:-${SNNSTUDY_LAVA_VENV:-/tmp/snnstudy-lava-venv}}"
log="$(mktemp)"
{
    python3 -m venv "$venv" &&
    "$venv/bin/pip" install -q torch==2.13.0 &&
    "$venv/bin/pip" install -q numpy h5py scipy networkx matplotlib asteval &&
    wheels="$(mktemp -d)" &&
    "$venv/bin/pip" download -q --no-deps --python-version 3.10 --only-binary=:all: \
        lava-nc==0.10.0 lava-dl==0.6.0 -d "$wheels" &&
    "$venv/bin/pip" install -q --no-deps --ignore-requires-python "$wheels"/*.whl
} >"$log" 2>&1
status=$?
if [ "$status" -ne 0 ]; then
    echo "lava.sh: could not build the Lava venv (see below); the Lava reader test will skip" >&2
    tail -5 "$log" >&2
    exit 0
fi
echo "$venv/bin/python"
