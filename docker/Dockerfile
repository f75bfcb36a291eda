# syntax=docker/dockerfile:1
# asyncwm images, two kinds built from one Dockerfile (build argument KIND):
#   cpu   the Ray head, the MLflow server, the driver and CPU-only Ray workers: torch's CPU build
#         (no CUDA libraries), about a quarter of the CUDA image;
#   cuda  GPU Ray workers only: torch's CUDA 12.8 build (+cu128), which runs on NVIDIA drivers >= 570
#         (the R570 branch common on H100 hosts; PyPI's default torch 2.13 wheel is the CUDA 13.0 build,
#         which needs a driver >= 580 and silently leaves torch without a GPU on older ones).
# Each checks its torch build when it is built (`python -m jobs.hardware --expect-cuda ...`); the GPU
# worker also checks at start that torch can use the GPU (compose.yaml).
#
# Build (from the repository root; compose.yaml does the same):
#   docker build -f docker/Dockerfile -t asyncwm:latest .
#   docker build -f docker/Dockerfile --build-arg KIND=cuda -t asyncwm-cuda:latest .
#
# Base image: python:3.11-slim-bookworm, not nvidia/cuda:*-runtime.
#   * The CUDA user-space libraries come with the torch wheel: the +cu128 wheel pulls cuBLAS/cuDNN/
#     NCCL/the CUDA runtime as nvidia-* wheels, so a CUDA base image would only add a second, unused
#     copy of the same libraries (several GB). The host's driver (libcuda, libnvidia-ml,
#     libEGL_nvidia) is mounted at run time by the NVIDIA Container Toolkit for containers that
#     reserve a GPU.
#   * The project needs Python >= 3.11 (pyproject.toml); nvidia/cuda:12.x-ubuntu22.04 ships 3.10.
#   * It is the same Debian release (bookworm) and Python minor as the development machine.
#   * MuJoCo's EGL falls back to Mesa's software renderer where no NVIDIA GPU is attached.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG KIND=cpu
FROM ${PYTHON_IMAGE} AS base

# MuJoCo offscreen rendering through EGL (no X server):
#   libegl1 + libopengl0 + libglvnd0  the GLVND dispatch libraries MuJoCo's EGL backend opens,
#   libgl1 + libglfw3                 the GLFW / GLX path (MUJOCO_GL=glfw, e.g. with an X socket),
#   libegl-mesa0 + libgl1-mesa-dri    software EGL (llvmpipe) where no NVIDIA GPU is attached.
# procps: `ps` for `ray stack` / debugging a stuck worker.
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      ca-certificates libegl1 libopengl0 libglvnd0 libgl1 libglfw3 libegl-mesa0 libgl1-mesa-dri procps \
 && rm -rf /var/lib/apt/lists/*

# GLVND finds NVIDIA's EGL implementation through this vendor file (the toolkit mounts the
# library itself when the "graphics" driver capability is requested).
RUN mkdir -p /usr/share/glvnd/egl_vendor.d \
 && printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "libEGL_nvidia.so.0"}}\n' \
      > /usr/share/glvnd/egl_vendor.d/10_nvidia.json

# MUJOCO_GL/PYOPENGL_PLATFORM: headless EGL rendering.
ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Non-root runtime user. /app (code and venv) belongs to root, so the runtime user cannot change
# the code it runs. /runs (results, artifacts, checkpoints shared by every node), /mlflow (the
# tracking DB) and /mlflow-artifacts exist and belong to the user, so named volumes mounted there
# start out writable by it (Docker copies the mount point's ownership into a new volume).
# APP_UID / APP_GID: the host user who owns docker/secrets/ray_token (compose passes them); a gid
# the base image already uses (20 on macOS, 100 "users") is shared (-o); root is refused.
ARG APP_UID=1000
ARG APP_GID=1000
RUN if [ "${APP_UID}" = 0 ]; then echo "APP_UID=0: build with a non-root host user's uid" >&2; exit 1; fi \
 && groupadd -o --gid "${APP_GID}" app \
 && useradd -o --uid "${APP_UID}" --gid "${APP_GID}" --create-home --shell /bin/bash app \
 && mkdir -p /app /runs /mlflow /mlflow-artifacts \
 && chown app:app /runs /mlflow /mlflow-artifacts \
 && chmod 0700 /runs /mlflow /mlflow-artifacts

WORKDIR /app
# The context is an allow-list (docker/Dockerfile.dockerignore): code, configs and setup.sh only.
COPY . /app

# The install is the README's: ./setup.sh (one source of truth), with the kind's torch build, as
# root into /app/.venv, without the test extras (EXTRAS= empty). setup.sh installs the project
# with uv, whose download cache is a cache mount like pip's (copied from, not linked: the mount is
# another file system), so neither enters a layer. mlflow[auth] adds the basic-auth
# server app (Flask-WTF) for the MLflow service of compose.yaml. The torch build comes from
# PyTorch's public wheel index for TORCH_CHANNEL (cpu, cu128, ...); a private index is a build
# secret (its URL may hold a token; a build ARG would stay in the image history, a secret mount
# never enters a layer), used beside PyTorch's:
#   PIP_EXTRA_INDEX_URL=https://pypi.example.internal/simple docker buildx build \
#     --secret id=PIP_EXTRA_INDEX_URL,env=PIP_EXTRA_INDEX_URL -f docker/Dockerfile --build-arg KIND=cuda .
# (PIP_INDEX_URL likewise replaces PyPI.) Another CUDA build: --build-arg TORCH_CHANNEL=cu126
# --build-arg TORCH_SPEC=torch==2.13.0+cu126 --build-arg TORCH_CUDA=12.6.
# `rm -rf .venv`: a build context copied without the ignore file must not reuse a host venv.

# ---- the torch build of each kind: KIND=cpu (head, MLflow, driver, CPU workers) or KIND=cuda (GPU workers)
FROM base AS kind-cpu
ENV ASYNCWM_TORCH_SPEC=torch==2.13.0+cpu \
    ASYNCWM_TORCH_CHANNEL=cpu \
    ASYNCWM_TORCH_CUDA=none \
    ASYNCWM_SERVER_PACKAGES=mlflow-auth

# NVIDIA_DRIVER_CAPABILITIES: besides compute and utility (nvidia-smi, NVML for Ray's GPU detection)
# mount the driver's graphics (EGL) libraries. Which GPUs a container sees is left to the GPU
# reservation (compose.yaml deploy.resources.reservations.devices / `docker run --gpus`).
# ASYNCWM_TORCH_CUDA: the CUDA build the worker's start-up check expects (compose.yaml).
FROM base AS kind-cuda
ENV ASYNCWM_TORCH_SPEC=torch==2.13.0+cu128 \
    ASYNCWM_TORCH_CHANNEL=cu128 \
    ASYNCWM_TORCH_CUDA=12.8 \
    ASYNCWM_SERVER_PACKAGES= \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics

# ---- the image: one install for both kinds (TORCH_SPEC / TORCH_CHANNEL / TORCH_CUDA override the kind's)
FROM kind-${KIND} AS image
ARG TORCH_SPEC
ARG TORCH_CHANNEL
ARG TORCH_CUDA
RUN --mount=type=cache,target=/root/.cache/pip \
    --mount=type=cache,target=/root/.cache/uv \
    --mount=type=secret,id=PIP_INDEX_URL,env=PIP_INDEX_URL,required=false \
    --mount=type=secret,id=PIP_EXTRA_INDEX_URL,env=PIP_EXTRA_INDEX_URL,required=false \
    rm -rf .venv asyncwm-runs \
 && export UV_LINK_MODE=copy \
 && channel="${TORCH_CHANNEL:-$ASYNCWM_TORCH_CHANNEL}" cuda="${TORCH_CUDA:-$ASYNCWM_TORCH_CUDA}" \
 && export PIP_EXTRA_INDEX_URL="${PIP_EXTRA_INDEX_URL:+$PIP_EXTRA_INDEX_URL }https://download.pytorch.org/whl/${channel}" \
 && TORCH_SPEC="${TORCH_SPEC:-$ASYNCWM_TORCH_SPEC}" EXTRAS= PYTHON=python3 ./setup.sh \
 && if [ -n "${ASYNCWM_SERVER_PACKAGES}" ]; then \
      .venv/bin/python -m pip install -q "mlflow[auth]==$(.venv/bin/python -c 'import mlflow; print(mlflow.__version__)')"; fi \
 && .venv/bin/python -m jobs.hardware --expect-cuda "${cuda}" \
 && ! .venv/bin/python -c "import pytest" 2>/dev/null
# the commit the image was built from (no .git in the image): `CODE_VERSION=$(git rev-parse --short=12 HEAD)`
ARG CODE_VERSION=
ENV PATH=/app/.venv/bin:${PATH} \
    PYTHONDONTWRITEBYTECODE=1 \
    ASYNCWM_CODE_VERSION=${CODE_VERSION}
USER app
# `docker run asyncwm plan --profile paper`; compose overrides the entrypoint for ray / mlflow.
ENTRYPOINT ["asyncwm"]
CMD ["--help"]
