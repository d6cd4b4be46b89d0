#!/usr/bin/env bash
# Create .venv (if missing) and install rtidp with the CPU build of torch. Idempotent; says what it does.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $("$PY" --version 2>&1)"
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch first and pinned: a bare `torch` requirement could pull a multi-GB CUDA build.
echo "setup: torch 2.13.0 (CPU build; about 1 minute on a fresh .venv)"
python -m pip install -q "torch==2.13.0" 2>&1 | grep -v "^WARNING: Location" || true
echo "setup: rtidp and its extras (test, fast = onnxruntime, robosuite = robosuite + mujoco, blockpush = pybullet, ray = Ray core for --executor ray, an 81 MB wheel, about 15 s; 1-2 minutes fresh)"
python -m pip install -q -e ".[test,fast,robosuite,blockpush,ray]" 2>&1 | grep -v "^WARNING: Location" || true
# openpi's websocket client, which the serve tests drive unmodified: without its dependencies (dm-tree and pillow are
# for its image tools; websockets, msgpack and numpy come with rtidp)
echo "setup: openpi-client (the serve tests' reference client, --no-deps)"
python -m pip install -q --no-deps "openpi-client==0.1.2" 2>&1 | grep -v "^WARNING: Location" || true
# robosuite logs warnings about optional parts on import; they are noise here, an import failure is not
if ! err=$(python -c "import torch, rtidp, robosuite, pybullet, openpi_client.websocket_client_policy; assert torch.__version__.startswith('2.13.0'), torch.__version__" 2>&1); then
  echo "$err" >&2
  exit 1
fi
echo "setup: done (.venv: torch $(python -c 'import torch; print(torch.__version__)'), rtidp $(python -c 'import rtidp; print(rtidp.__version__)'))"
