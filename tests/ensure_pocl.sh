#!/bin/sh
# Installs the distribution's PoCL beside PyPI's when PyPI's cannot compile on this CPU.
# PyPI's pocl-binary-distribution 3.0 is built on LLVM 14, which does not know CPUs newer
# than itself (AMD Zen 5: every build fails with "unknown target CPU 'generic'");
# Debian's PoCL 3.1 (LLVM 15) picks a known target there. radfoam_cl's device choice
# skips a device that cannot build kernels, so the second platform is used where the
# first fails. Never fails by itself: where nothing can be installed it says why, and
# the tests then fail with the device choice's own one-line error.
PYTHON=${1:-.venv/bin/python}
if "$PYTHON" -c 'import radfoam_cl as rf; rf.choose_device("pocl")' >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "ensure_pocl: no PoCL here builds kernels and none can be installed (needs root and apt-get): install your distribution's PoCL (pocl-opencl-icd)"
    exit 0
fi
echo "ensure_pocl: PyPI's PoCL cannot compile for this CPU; installing Debian's pocl-opencl-icd"
export DEBIAN_FRONTEND=noninteractive
if ! apt-get install -y -qq --no-install-recommends pocl-opencl-icd >/dev/null 2>&1; then
    apt-get update -qq >/dev/null 2>&1
    apt-get install -y -qq --no-install-recommends pocl-opencl-icd >/dev/null 2>&1 ||
        echo "ensure_pocl: apt-get could not install pocl-opencl-icd"
fi
exit 0
