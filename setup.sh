#!/usr/bin/env bash
# Set up a fresh machine: .venv with the pinned packages, and an offscreen OpenGL (OSMesa) so that
# evaluate.py can render Figure 5's frames. On a machine whose nvidia-smi sees an NVIDIA GPU, JAX
# comes with its CUDA 12 plugins (the pinned JAX version); elsewhere the CPU build.
# JAX_BUILD=cpu or JAX_BUILD=cuda12 chooses instead. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")"
build=${JAX_BUILD:-auto}
if [ "$build" = auto ]; then
  build=cpu
  if command -v nvidia-smi >/dev/null && nvidia-smi -L 2>/dev/null | grep -q '^GPU '; then
    build=cuda12
  fi
fi
if [ "$build" != cpu ] && [ "$build" != cuda12 ]; then
  echo "error: JAX_BUILD $build must be auto, cpu or cuda12" >&2
  exit 2
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
if [ "$build" = cuda12 ]; then
  jax=$(grep -E '^jax==' requirements.txt | cut -d= -f3)
  .venv/bin/python -m pip install -q --disable-pip-version-check "jax[cuda12]==$jax"
fi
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
echo "setup: .venv ready ($(.venv/bin/python -c 'import jax, mujoco
print("jax", jax.__version__, "on", jax.default_backend(), "(" + ", ".join(
    sorted({d.device_kind for d in jax.devices()})) + "), mujoco", mujoco.__version__)'))"
