#!/usr/bin/env bash
# One-time (and idempotent) set-up: a virtual environment in .venv with metarelabel installed editable.
# torch==2.13.0 (the CPU build) is installed first when no torch is importable, so that pip does not pull a
# multi-GB CUDA build to satisfy the package's torch range.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  .venv/bin/pip install --quiet --disable-pip-version-check "torch==2.13.0"
fi
stamp=.venv/.metarelabel-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/pip install --quiet --disable-pip-version-check -e ".[dev,ray,wandb,tensorboard,docs]"
  touch "$stamp"
fi
