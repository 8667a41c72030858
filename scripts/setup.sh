#!/usr/bin/env bash
# One-shot setup on a fresh Debian machine: system library for open3d, a virtualenv in .venv,
# and fabslam installed into it (editable) with its test tools.
set -euo pipefail
cd "$(dirname "$0")/.."
echo "setup: when this is done, run: source .venv/bin/activate   (or call .venv/bin/fabslam)"
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if command -v apt-get >/dev/null 2>&1; then
        SUDO=""
        [ "$(id -u)" -ne 0 ] && SUDO="sudo"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "setup: libusb-1.0 is needed by open3d; install it with your package manager" >&2
    fi
fi
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# --no-compile: pip would byte-compile every installed module (158 MB of .pyc, ~20 s of CPU
# on a 2-core machine, measured with compileall over the venv's site-packages); Python
# compiles the few it imports on first use instead.
.venv/bin/python -m pip install -q --no-compile -e '.[test]'
echo "setup: done. Activate with 'source .venv/bin/activate' or call .venv/bin/fabslam"
