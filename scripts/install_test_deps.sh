#!/usr/bin/env bash
# Test dependencies that are not Python packages: headless Chromium for tests/server/test_browser.py.
# Playwright (the `dev` extra) drives this system Chromium through `executable_path`; it never
# downloads a browser of its own (`playwright install` is not needed and is not run).
# Idempotent: does nothing when /usr/bin/chromium is already there. Needs root (apt-get).
set -euo pipefail

if [ -x /usr/bin/chromium ]; then
    echo "install_test_deps: chromium present ($(/usr/bin/chromium --version 2>/dev/null || echo unknown version))"
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install_test_deps: apt-get not found; install Chromium by hand (tests/server/test_browser.py skips without it)" >&2
    exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
        echo "install_test_deps: not root and no sudo; tests/server/test_browser.py will skip" >&2; exit 0; fi
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
echo "install_test_deps: installed $(/usr/bin/chromium --version 2>/dev/null || echo chromium)"
