#!/usr/bin/env bash
# One source of truth for installing asyncwm (used by the README, .ci/run and docker/Dockerfile).
# torch is installed first: TORCH_SPEC defaults to the CPU build of this machine; the Docker image
# passes a CUDA build. Then the project and its extras from pyproject.toml: EXTRAS (default "test";
# the Docker image sets EXTRAS= to install without them).
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
VENV=${VENV:-.venv}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
EXTRAS=${EXTRAS-test}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "$TORCH_SPEC"
"$VENV/bin/python" -m pip install -q -e ".${EXTRAS:+[$EXTRAS]}"
"$VENV/bin/python" -c "import torch, ray, mlflow, pyarrow, gymnasium, mujoco, stable_baselines3; print('asyncwm set-up ok: torch', torch.__version__, 'ray', ray.__version__, 'mlflow', mlflow.__version__)"
