#!/usr/bin/env bash
# One source of truth for installing asyncwm (used by the README, .ci/run and docker/Dockerfile).
# torch is installed first: TORCH_SPEC defaults to the CPU build of this machine; the Docker image
# passes a CUDA build. Then the project and its extras from pyproject.toml (with uv, see below):
# EXTRAS (default "test"; the Docker image sets EXTRAS= to install without them).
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
# --no-compile, then compileall on every core: pip byte-compiles torch's files on one (24-26 s here,
# against 6-7 s to install and 10 s to compile). The byte-code matters: without it, where
# PYTHONDONTWRITEBYTECODE is set, every process compiles each module it imports. As pip does, a
# file that does not compile (torch ships one in Python 3.12 syntax) is skipped. What uv or pip
# install next they compile themselves.
"$VENV/bin/python" -m pip install -q --no-compile "$TORCH_SPEC"
"$VENV/bin/python" -m compileall -qq -j 0 "$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" || true
# The project with uv where it can be had: uv unpacks the ~160 packages in parallel (63 s for the
# whole set-up from a clean clone on 2 cores, against 104 s with pip; the same versions). uv reads
# neither pip's config nor its torch cap, so the torch just installed is pinned by a constraint
# (nothing replaces that build), pip's index / find-links / certificate variables are passed on
# as uv's, and with an extra index uv weighs every index as pip does (unsafe-best-match) instead
# of taking a package from the first index that has it. INSTALLER=pip uses pip throughout, and
# so does a host where uv cannot be installed or fails to install the project.
INSTALLER=${INSTALLER:-uv}
case "$INSTALLER" in uv|pip) ;; *) echo "setup.sh: INSTALLER must be uv or pip, not '$INSTALLER'" >&2; exit 2 ;; esac
pip_project() { "$VENV/bin/python" -m pip install -q -e ".${EXTRAS:+[$EXTRAS]}"; }
uv_project() {
  local pin
  pin="$(mktemp)"
  "$VENV/bin/python" -c "from importlib.metadata import version; print('torch==' + version('torch'))" > "$pin"
  (
    if [ -n "${PIP_INDEX_URL:-}" ] && [ -z "${UV_INDEX_URL:-}" ]; then export UV_INDEX_URL="$PIP_INDEX_URL"; fi
    if [ -n "${PIP_EXTRA_INDEX_URL:-}" ] && [ -z "${UV_EXTRA_INDEX_URL:-}" ]; then
      export UV_EXTRA_INDEX_URL="$PIP_EXTRA_INDEX_URL" UV_INDEX_STRATEGY="${UV_INDEX_STRATEGY:-unsafe-best-match}"
    fi
    if [ -n "${PIP_FIND_LINKS:-}" ] && [ -z "${UV_FIND_LINKS:-}" ]; then export UV_FIND_LINKS="${PIP_FIND_LINKS// /,}"; fi
    if [ -n "${PIP_CERT:-}" ] && [ -z "${SSL_CERT_FILE:-}" ]; then export SSL_CERT_FILE="$PIP_CERT"; fi
    "$VENV/bin/python" -m uv pip install --python "$VENV/bin/python" -q --compile-bytecode --constraint "$pin" \
      -e ".${EXTRAS:+[$EXTRAS]}"
  )
  local rc=$?
  rm -f "$pin"
  return $rc
}
if [ "$INSTALLER" = pip ]; then
  pip_project
elif ! "$VENV/bin/python" -m pip install -q uv; then
  echo "setup.sh: uv could not be installed; installing the project with pip" >&2
  pip_project
elif ! uv_project; then
  echo "setup.sh: uv failed to install the project; installing it with pip" >&2
  pip_project
fi
"$VENV/bin/python" -c "import torch, ray, mlflow, pyarrow, gymnasium, mujoco, stable_baselines3; print('asyncwm set-up ok: torch', torch.__version__, 'ray', ray.__version__, 'mlflow', mlflow.__version__)"
