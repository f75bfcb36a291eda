# asyncwm on one Docker host: a Ray head, N GPU Ray workers, an MLflow tracking server, and a
# driver you start on demand. Two images (docker/Dockerfile, build argument KIND): asyncwm (CPU-only torch) for
# the head, MLflow, the driver and CPU workers; asyncwm-cuda (torch +cu128) for GPU workers only. Every published port is bound to 127.0.0.1 (services
# listen on 127.0.0.1 unless the user asks otherwise); inside the compose network the services
# listen on 0.0.0.0 so that they can reach each other by service name. The GCS port 6379 is not
# published at all (only the workers in the compose network use it).
#
# Authentication (both fail closed: nothing starts without its secrets). Create once, next to
# this file, two files that never enter the image (the build context is an allow-list):
#   mkdir -p docker/secrets && python3 -c "import secrets; print(secrets.token_hex(32))" > docker/secrets/ray_token
#   printf 'MLFLOW_TRACKING_USERNAME=admin\nMLFLOW_TRACKING_PASSWORD=%s\nMLFLOW_FLASK_SERVER_SECRET_KEY=%s\n' \
#     "$(python3 -c 'import secrets; print(secrets.token_hex(16))')" \
#     "$(python3 -c 'import secrets; print(secrets.token_hex(16))')" > docker/.env && chmod 600 docker/.env docker/secrets/ray_token
# and build and start with your uid and gid (APP_UID=$(id -u) APP_GID=$(id -g) docker compose ... up --build):
# the token is mounted with its host owner and mode, so the containers' user must be its owner.
# * Ray: token auth (RAY_AUTH_MODE=token) on every node and the driver; the token is the Docker
#   secret `ray_token` (RAY_AUTH_TOKEN_PATH). From the host: RAY_AUTH_MODE=token
#   RAY_AUTH_TOKEN_PATH=docker/secrets/ray_token asyncwm run --address ray://127.0.0.1:10001 ...;
#   the dashboard asks for the token.
# * MLflow: the basic-auth app (--app-name basic-auth, docker/mlflow-auth.ini); the admin user and
#   every client take their credentials from MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD
#   (docker/.env, read by compose for ${...}); never put them into a URI (asyncwm refuses that).
# Token auth and basic auth do not encrypt: across hosts use TLS or an SSH tunnel
# (ssh -L 8265:127.0.0.1:8265 -L 10001:127.0.0.1:10001 -L 5000:127.0.0.1:5000 head-host).
# Swarm (docker stack deploy) ignores the 127.0.0.1 prefix of a published port and listens on
# every interface of every node: under Swarm remove the `ports` and reach the services through an
# SSH tunnel or an authenticating TLS proxy.
#
# Hardening: no-new-privileges, every capability dropped, a read-only root file system (tmpfs
# for /tmp, Ray's session folder, and $HOME); writable state lives on the named volumes only.
#
#   APP_UID=$(id -u) APP_GID=$(id -g) docker compose -f docker/compose.yaml up -d --build   # head, 1 worker, mlflow
#   docker compose -f docker/compose.yaml up -d --scale ray-worker=3 # more workers
#   docker compose -f docker/compose.yaml --profile driver run --rm driver   # run the paper grid
#   docker compose -f docker/compose.yaml --profile driver run --rm driver \
#       status --profile paper --root /runs/paper                     # any asyncwm subcommand
#   docker compose -f docker/compose.yaml down                        # volumes are kept
#
# Ray dashboard http://127.0.0.1:8265, MLflow UI http://127.0.0.1:5000 (from this host only).
#
# GPUs: Docker's count-based GPU reservation is not an allocator; every replica that asks for
# `count: N` gets the host's first N GPUs, and Ray would count those GPUs once per replica. On
# one host keep one GPU worker with all GPUs (RAY_WORKER_GPUS=all, the default): Ray packs the
# profile's fractional GPU tasks (paper: train, finetune, control 0.125 GPU; probes on CPU) onto them. Scale
# ray-worker across hosts only outside Swarm, which cannot deploy this file as is (it refuses the GPU
# reservation below and ignores build: and depends_on; README, Security), and add CPU
# capacity with the GPU-less `ray-worker-cpu` (profile "cpu"), which is also the worker of a host
# without GPUs:
#   docker compose -f docker/compose.yaml --profile cpu up -d --scale ray-worker=0 --scale ray-worker-cpu=2
#
# Shared store: the `runs` volume is mounted at /runs on the head, every worker, the driver
# and (read-only) MLflow, so every node sees the same <root> (results, artifacts, checkpoints).
# It is a local volume, i.e. shared by the containers of this host; for several hosts back it
# with NFS (see the commented driver_opts at the bottom).

x-asyncwm: &asyncwm
  image: asyncwm:${ASYNCWM_TAG:-latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    # the image user's uid/gid: set them to the host user's (APP_UID=$(id -u) APP_GID=$(id -g)), who owns
    # docker/secrets/ray_token: compose mounts a file secret with its host owner and mode (600)
    args: {KIND: cpu, APP_UID: "${APP_UID:-1000}", APP_GID: "${APP_GID:-1000}", CODE_VERSION: "${CODE_VERSION:-}"}
  init: true             # reap Ray's child processes, forward SIGTERM
  restart: unless-stopped
  environment: &asyncwm-env
    MUJOCO_GL: egl
    RAY_DEDUP_LOGS: "0"
    RAY_USAGE_STATS_ENABLED: "0"
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN_PATH: /run/secrets/ray_token
    MLFLOW_TRACKING_USERNAME: ${MLFLOW_TRACKING_USERNAME:-}
    MLFLOW_TRACKING_PASSWORD: ${MLFLOW_TRACKING_PASSWORD:-}
  secrets: [ray_token]
  networks: [asyncwm]
  security_opt: ["no-new-privileges:true"]
  cap_drop: [ALL]
  read_only: true
  tmpfs: [/tmp, /home/app]

services:
  ray-head:
    <<: *asyncwm
    hostname: ray-head
    # The head schedules but runs no jobs (num-cpus 0): its CPUs stay free for the GCS, the
    # dashboard and the Ray client server that the driver connects to.
    entrypoint: ["ray"]
    command:
      - start
      - --head
      - --block
      - --port=6379
      - --num-cpus=0
      - --num-gpus=0
      - --dashboard-host=0.0.0.0
      - --dashboard-port=8265
      - --ray-client-server-port=10001
      - --disable-usage-stats
    ports:                        # no 6379: the GCS is reached inside the compose network only
      - "127.0.0.1:8265:8265"     # dashboard / job submission API
      - "127.0.0.1:10001:10001"   # Ray client: asyncwm run --address ray://127.0.0.1:10001
    shm_size: 2gb                 # Ray's object store lives in /dev/shm (Docker's default is 64 MB)
    volumes:
      - runs:/runs
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "ray-head:6379"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 20s

  ray-worker:
    <<: *asyncwm
    image: asyncwm-cuda:${ASYNCWM_TAG:-latest}
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args: {KIND: cuda, APP_UID: "${APP_UID:-1000}", APP_GID: "${APP_GID:-1000}", CODE_VERSION: "${CODE_VERSION:-}"}
    # No hostname, container_name or published port: replicas must be interchangeable.
    # Start-up check: torch is the image's CUDA build and can use the reserved GPU with this host's
    # driver (else the container exits with the reason instead of joining with GPUs torch cannot use).
    entrypoint: ["/bin/sh", "-c", "python -m jobs.hardware --require-cuda --expect-cuda \"$${ASYNCWM_TORCH_CUDA}\" && exec ray \"$$@\"", "ray"]
    command:
      - start
      - --address=ray-head:6379
      - --block
      - --disable-usage-stats
    # Ray detects the CPUs and the GPUs the reservation below makes visible.
    shm_size: 8gb
    volumes:
      - runs:/runs
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: 1               # or: docker compose up --scale ray-worker=N
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: ${RAY_WORKER_GPUS:-all}
              capabilities: [gpu]

  ray-worker-cpu:
    <<: *asyncwm
    # The same worker without a GPU reservation (a reservation fails on hosts without the
    # NVIDIA runtime). Opt-in: profile "cpu"; scalable like ray-worker.
    profiles: ["cpu"]
    entrypoint: ["ray"]
    command:
      - start
      - --address=ray-head:6379
      - --block
      - --num-gpus=0
      - --disable-usage-stats
    shm_size: 4gb
    volumes:
      - runs:/runs
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: 1

  mlflow:
    <<: *asyncwm
    hostname: mlflow
    # Backend: sqlite on the `mlflow-db` volume, written by this one server process only
    # (workers talk HTTP), so the sqlite pitfalls of many writers do not arise and no
    # database driver outside pyproject.toml is needed. --workers 1 keeps it a single writer.
    # --allowed-hosts: MLflow rejects Host headers other than localhost/private IPs by default;
    # the workers send "mlflow:5000".
    # --app-name basic-auth: every request needs a user (docker/mlflow-auth.ini); the admin is
    # created on the first start from the same variables the clients use.
    environment:
      <<: *asyncwm-env
      MLFLOW_AUTH_CONFIG_PATH: /app/docker/mlflow-auth.ini
      MLFLOW_AUTH_ADMIN_USERNAME: ${MLFLOW_TRACKING_USERNAME:-}
      MLFLOW_AUTH_ADMIN_PASSWORD: ${MLFLOW_TRACKING_PASSWORD:-}
      MLFLOW_FLASK_SERVER_SECRET_KEY: ${MLFLOW_FLASK_SERVER_SECRET_KEY:-}
    secrets: []
    entrypoint: ["mlflow"]
    command:
      - server
      - --app-name=basic-auth
      - --host=0.0.0.0
      - --port=5000
      - --workers=1
      - --backend-store-uri=sqlite:////mlflow/mlflow.db
      - --serve-artifacts
      - --artifacts-destination=/mlflow-artifacts
      - --allowed-hosts=mlflow,mlflow:*,localhost,localhost:*,127.0.0.1,127.0.0.1:*
    ports:
      - "127.0.0.1:5000:5000"
    volumes:
      - mlflow-db:/mlflow
      - mlflow-artifacts:/mlflow-artifacts
      - runs:/runs:ro           # artifacts that runs logged to file:///runs/... stay viewable
    healthcheck:
      # /health needs no credentials
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:5000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 30s

  driver:
    <<: *asyncwm
    # Started on demand only (profile "driver"); one-shot, so no restart policy.
    profiles: ["driver"]
    restart: "no"
    # The driver is a Ray client of the head (it plans, skips committed keys, submits tasks and
    # consumes them with ray.wait); `--address auto` works instead when the command runs on a
    # Ray node, e.g. `docker compose exec ray-head asyncwm run --address auto ...`.
    command:
      - run
      - --profile=paper
      - --study=all
      - --address=ray://ray-head:10001
      - --tracking-uri=http://mlflow:5000
      - --root=/runs/paper
    volumes:
      - runs:/runs
    depends_on:
      ray-head:
        condition: service_healthy
      mlflow:
        condition: service_healthy

networks:
  asyncwm: {}

secrets:
  ray_token:
    file: ./secrets/ray_token     # docker/secrets/ray_token: see the top of this file; never in the image

volumes:
  runs: {}
  # runs:                    # several hosts: one NFS export mounted by every node
  #   driver_opts:
  #     type: nfs
  #     o: "addr=nfs.example.internal,rw,nfsvers=4"
  #     device: ":/export/asyncwm-runs"
  mlflow-db: {}
  mlflow-artifacts: {}
