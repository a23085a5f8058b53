#!/usr/bin/env bash
# Set up a fresh machine: .venv with the pinned packages (CPU JAX), and an offscreen OpenGL
# (OSMesa) so that evaluate.py can render Figure 5's frames. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")"
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  sudo=""
  if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null; then sudo="sudo -n"; fi
  if command -v apt-get >/dev/null && { $sudo apt-get install -y -q libosmesa6 >/dev/null 2>&1 ||
       { $sudo apt-get update -q >/dev/null 2>&1 && $sudo apt-get install -y -q libosmesa6 >/dev/null 2>&1; }; }; then
    echo "setup: installed libosmesa6 (offscreen rendering)"
  else
    echo "setup: no libosmesa6 (needs apt-get as root); Figure 5 will show speeds without rendered frames"
  fi
fi
echo "setup: .venv ready ($(.venv/bin/python -c 'import jax, mujoco; print("jax", jax.__version__, "mujoco", mujoco.__version__)'))"
