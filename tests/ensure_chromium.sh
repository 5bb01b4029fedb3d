#!/bin/sh
# Installs Debian's chromium for the browser test (tests/test_viewer.py) when it is
# missing. Never fails `make test`: where it cannot be installed (not root, no apt-get,
# no package registry) it says why and the browser test is skipped.
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "ensure_chromium: chromium is missing and cannot be installed here (needs root and apt-get); the browser test will be skipped"
    exit 0
fi
echo "ensure_chromium: installing Debian's chromium for the browser test"
export DEBIAN_FRONTEND=noninteractive
if ! apt-get install -y -qq chromium >/dev/null 2>&1; then
    apt-get update -qq >/dev/null 2>&1
    apt-get install -y -qq chromium >/dev/null 2>&1 ||
        echo "ensure_chromium: apt-get could not install chromium; the browser test will be skipped"
fi
exit 0
