#!/usr/bin/env bash
# Create .venv (if missing) and install rtidp with the CPU build of torch. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch first and pinned: a bare `torch` requirement could pull a multi-GB CUDA build.
python -m pip install -q "torch==2.13.0" 2>&1 | grep -v "^WARNING: Location" || true
python -m pip install -q -e ".[test,fast,robosuite]" 2>&1 | grep -v "^WARNING: Location" || true
python -c "import torch, rtidp, robosuite; assert torch.__version__.startswith('2.13.0'), torch.__version__"
