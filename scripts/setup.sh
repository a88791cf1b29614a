#!/usr/bin/env bash
# Set up causal-act on a fresh machine: system GL libraries for headless rendering (if missing),
# a virtual environment in .venv, and the package with its test extras. Safe to rerun.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "causal-act needs Python >= 3.11 (found: $("$PYTHON" --version 2>&1)); set PYTHON=python3.11" >&2
  exit 1
fi

# Headless OpenGL: EGL (Mesa on CPU, NVIDIA on GPU) or OSMesa. Install Mesa's if neither is present.
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
if [ "$(uname -s)" = "Linux" ] && ! have_lib 'libEGL.so' && ! have_lib 'libOSMesa.so'; then
  pkgs="libegl1 libgl1-mesa-dri libosmesa6"
  if command -v apt-get >/dev/null; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    echo "Installing system GL libraries for headless rendering: $pkgs"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq $pkgs
  else
    echo "warning: no EGL or OSMesa library found; install your distribution's Mesa EGL/OSMesa packages" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# The package asks for torch and torchvision ranges (it installs beside LeRobot's torch); this set-up installs the
# exact releases whose wheels lie on this machine's disk, the versions the repository's results were made with.
TORCH_PINS=("torch==2.14.1" "torchvision==0.29.1")
.venv/bin/python -m pip install --quiet -e ".[test]" "${TORCH_PINS[@]}"
.venv/bin/python -c "import causal_act, mujoco, torch; print('causal-act', causal_act.__version__, '| mujoco', mujoco.__version__, '| torch', torch.__version__)"
