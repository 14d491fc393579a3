#!/usr/bin/env bash
# Debian's chromium for the browser test of the MLflow links (tests/test_browser.py); prints its
# path, or nothing (and the test skips) when it cannot be installed.
set -uo pipefail
if ! command -v chromium >/dev/null; then
    if [ "$(id -u)" = 0 ]; then
        echo "browser: installing Debian's chromium" >&2
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >&2 \
            || { echo "browser: apt-get install chromium failed" >&2; exit 0; }
    else
        echo "browser: not root and no chromium installed" >&2; exit 0
    fi
fi
command -v chromium
