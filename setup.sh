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
# The project with uv where it can be had (INSTALLER=pip forces pip): it installs the ~160 packages
# in parallel, about 30 s against pip's 80 s on a 2-core machine. uv reads neither pip's config nor
# its torch cap, so the torch just installed is pinned by a constraint (nothing replaces that build)
# and pip's index variables are passed on as uv's.
INSTALLER=${INSTALLER:-uv}
if [ "$INSTALLER" = uv ] && "$VENV/bin/python" -m pip install -q uv 2>/dev/null \
    && "$VENV/bin/python" -m uv --version >/dev/null 2>&1; then
  pin="$(mktemp)"
  trap 'rm -f "$pin"' EXIT
  "$VENV/bin/python" -c "import torch; print('torch==' + torch.__version__)" > "$pin"
  if [ -n "${PIP_INDEX_URL:-}" ] && [ -z "${UV_INDEX_URL:-}" ]; then export UV_INDEX_URL="$PIP_INDEX_URL"; fi
  if [ -n "${PIP_EXTRA_INDEX_URL:-}" ] && [ -z "${UV_EXTRA_INDEX_URL:-}" ]; then
    export UV_EXTRA_INDEX_URL="$PIP_EXTRA_INDEX_URL"
  fi
  "$VENV/bin/python" -m uv pip install --python "$VENV/bin/python" -q --compile-bytecode --constraint "$pin" \
    -e ".${EXTRAS:+[$EXTRAS]}"
else
  "$VENV/bin/python" -m pip install -q -e ".${EXTRAS:+[$EXTRAS]}"
fi
"$VENV/bin/python" -c "import torch, ray, mlflow, pyarrow, gymnasium, mujoco, stable_baselines3; print('asyncwm set-up ok: torch', torch.__version__, 'ray', ray.__version__, 'mlflow', mlflow.__version__)"
