"""docker/: the compose file keeps services on 127.0.0.1, scales workers, shares the store, turns
authentication on and hardens every container; the image installs through setup.sh without test
extras, from an allow-listed context, with build secrets as secret mounts. No Docker engine needed
(`docker-compose config` only parses)."""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
COMPOSE = REPO / "docker" / "compose.yaml"
DOCKERFILE = REPO / "docker" / "Dockerfile"
DOCKERIGNORE = REPO / "docker" / "Dockerfile.dockerignore"
AUTH_INI = REPO / "docker" / "mlflow-auth.ini"
RAY_SERVICES = ("ray-head", "ray-worker", "ray-worker-cpu", "driver")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def _ports(service: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for p in service.get("ports", []):
        if isinstance(p, dict):      # long syntax
            out.append(f"{p.get('host_ip', '')}:{p.get('published', '')}:{p['target']}")
        else:
            out.append(str(p))
    return out


def _mounts(service: dict[str, Any]) -> dict[str, str]:
    """volume name -> mount path (short syntax 'name:/path[:mode]')."""
    out: dict[str, str] = {}
    for v in service.get("volumes", []):
        source, target = (v["source"], v["target"]) if isinstance(v, dict) else v.split(":")[:2]
        out[source] = target
    return out


def test_services_present(compose: dict[str, Any]) -> None:
    assert {"ray-head", "ray-worker", "mlflow", "driver"} <= set(compose["services"])


def test_every_published_port_is_loopback(compose: dict[str, Any]) -> None:
    published = [(name, p) for name, s in compose["services"].items() for p in _ports(s)]
    assert published, "the head and mlflow publish their ports"
    for name, port in published:
        assert re.fullmatch(r"127\.0\.0\.1:\d+:\d+(/tcp|/udp)?", port), f"{name} publishes {port!r} beyond 127.0.0.1"
    ports = {p.split(":")[1] for _, p in published}
    assert {"8265", "5000"} <= ports and "6379" not in ports, "the GCS port stays inside the compose network"


def test_worker_is_scalable_with_gpu_reservation(compose: dict[str, Any]) -> None:
    worker = compose["services"]["ray-worker"]
    assert "container_name" not in worker and "hostname" not in worker and not worker.get("ports")
    assert "replicas" in worker["deploy"]
    devices = worker["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    command = " ".join(worker["command"])
    assert "--address=ray-head:6379" in command and "--block" in command
    head = " ".join(compose["services"]["ray-head"]["command"])
    assert "--head" in head and "--block" in head


def test_runs_volume_shared_at_one_path(compose: dict[str, Any]) -> None:
    assert "runs" in compose["volumes"]
    paths = {name: _mounts(compose["services"][name]).get("runs") for name in ("ray-head", "ray-worker", "driver")}
    assert set(paths.values()) == {"/runs"}, paths
    driver = " ".join(compose["services"]["driver"]["command"])
    assert "--root=/runs/paper" in driver and "--tracking-uri=http://mlflow:5000" in driver
    assert "--profile=paper" in driver and ("ray://" in driver or "--address=auto" in driver)


def test_mlflow_server_has_its_own_stores(compose: dict[str, Any]) -> None:
    mlflow = compose["services"]["mlflow"]
    args = " ".join([*mlflow.get("entrypoint", []), *mlflow["command"]])
    assert "server" in args and "--host=0.0.0.0" in args and "--serve-artifacts" in args
    backend = re.search(r"--backend-store-uri=(\S+)", args).group(1)
    artifacts = re.search(r"--artifacts-destination=(\S+)", args).group(1)
    volume_at = {path: name for name, path in _mounts(mlflow).items()}
    assert backend.startswith(("sqlite:////", "postgresql"))
    if backend.startswith("sqlite:////"):      # the DB on its own named volume, not in the shared store
        db_dir = str(Path(backend[len("sqlite:///"):]).parent)
        assert volume_at.get(db_dir) in compose["volumes"] and volume_at[db_dir] != "runs"
    assert volume_at.get(artifacts) in compose["volumes"]


def test_dockerfile_installs_through_setup_sh() -> None:
    text = DOCKERFILE.read_text()
    run_lines = " ".join(line for line in text.replace("\\\n", " ").splitlines() if line.startswith("RUN"))
    assert "./setup.sh" in run_lines
    assert "TORCH_SPEC" in text and "MUJOCO_GL=egl" in text
    assert re.search(r"^USER (?!root)\S+", text, re.M), "runs as a non-root user"
    assert re.search(r"^WORKDIR /app$", text, re.M)
    assert re.search(r'^ENTRYPOINT \["asyncwm"\]', text, re.M)
    for pkg in ("libegl1", "libgl1", "libglfw3"):
        assert pkg in text


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed "
                    "(apt-get install docker-compose); only yaml-level checks ran")
def test_docker_compose_config_validates() -> None:
    p = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert p.returncode == 0, p.stderr


def _env(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment", {})
    return dict(e.split("=", 1) for e in env) if isinstance(env, list) else {k: str(v) for k, v in env.items()}


def test_ray_token_auth_everywhere(compose: dict[str, Any]) -> None:
    for name in RAY_SERVICES:
        service = compose["services"][name]
        env = _env(service)
        assert env.get("RAY_AUTH_MODE") == "token", name
        assert env.get("RAY_AUTH_TOKEN_PATH") == "/run/secrets/ray_token" and "RAY_AUTH_TOKEN" not in env, name
        assert "ray_token" in service["secrets"], name
    source = compose["secrets"]["ray_token"]["file"]
    assert not _in_image(str((COMPOSE.parent / source).resolve().relative_to(REPO))), "the token stays out of the image"
    # a file secret is mounted with its host owner and mode (600): every image's user takes the host
    # user's uid/gid from the environment, which the Dockerfile's useradd uses
    for name in RAY_SERVICES:
        args = compose["services"][name]["build"]["args"]
        assert args["APP_UID"] == "${APP_UID:-1000}" and args["APP_GID"] == "${APP_GID:-1000}", name
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert 'useradd -o --uid "${APP_UID}" --gid "${APP_GID}"' in dockerfile and "groupadd -o" in dockerfile
    assert '[ "${APP_UID}" = 0 ]' in dockerfile                      # root is refused, with a message


def test_mlflow_behind_basic_auth_with_credentials_from_the_environment(compose: dict[str, Any]) -> None:
    mlflow = compose["services"]["mlflow"]
    assert "--app-name=basic-auth" in mlflow["command"]
    env = _env(mlflow)
    for var in ("MLFLOW_AUTH_ADMIN_USERNAME", "MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_FLASK_SERVER_SECRET_KEY"):
        assert re.fullmatch(r"\$\{[A-Z_]+:-\}", env[var]), f"{var} comes from the environment, not a literal"
    assert env["MLFLOW_AUTH_CONFIG_PATH"] == "/app/docker/mlflow-auth.ini" and _in_image("docker/mlflow-auth.ini")
    ini = AUTH_INI.read_text()
    assert not re.search(r"^\s*admin_password\s*=", ini, re.M) and "sqlite:////mlflow/" in ini
    for name in ("ray-worker", "driver"):       # clients authenticate with the same variables
        assert _env(compose["services"][name])["MLFLOW_TRACKING_PASSWORD"] == "${MLFLOW_TRACKING_PASSWORD:-}"


def test_no_literal_secret_in_compose(compose: dict[str, Any]) -> None:
    for name, service in compose["services"].items():
        for var, value in _env(service).items():
            if re.search(r"PASSWORD|SECRET|TOKEN$", var):
                assert value.startswith("${"), f"{name}: {var} is a literal"


def test_every_service_is_hardened(compose: dict[str, Any]) -> None:
    for name, service in compose["services"].items():
        assert "no-new-privileges:true" in service["security_opt"], name
        assert service["cap_drop"] == ["ALL"] and not service.get("cap_add") and not service.get("privileged"), name
        assert service["read_only"] is True and "/tmp" in service["tmpfs"], name


def _ignore_patterns() -> list[str]:
    lines = [line.strip() for line in DOCKERIGNORE.read_text().splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def _in_image(path: str) -> bool:
    """Docker's rule: the last pattern matching the path (or a folder above it) decides."""
    parts = path.split("/")
    candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    included = True
    for pattern in _ignore_patterns():
        negate, pattern = pattern.startswith("!"), pattern.lstrip("!").rstrip("/")
        if pattern.startswith("**/"):
            hit = any(fnmatch.fnmatchcase(part, pattern[3:]) for part in parts)
        else:
            hit = any(fnmatch.fnmatchcase(c, pattern) for c in candidates)
        if hit:
            included = negate
    return included


def test_dockerignore_is_an_allow_list() -> None:
    assert _ignore_patterns()[0] == "*"
    for path in ("store/layout.py", "jobs/train.py", "configs/smoke.yaml", "setup.sh", "pyproject.toml", "README.md",
                 "docker/mlflow-auth.ini"):
        assert _in_image(path), path
    for path in (".env", "docker/.env", "docker/secrets/ray_token", "mlflow.db", "asyncwm-runs/smoke/mlflow.db",
                 "runs/results/x.parquet", ".venv/bin/python", ".git/config", "tests/test_store_results.py",
                 "store/.env.local", "store/__pycache__/layout.cpython-311.pyc", "id_rsa", "credentials.json"):
        assert not _in_image(path), path


def test_dockerfile_keeps_secrets_out_and_code_root_owned() -> None:
    text = DOCKERFILE.read_text()
    joined = text.replace("\\\n", " ")
    instructions = [line for line in joined.splitlines() if line and not line.startswith("#")]
    assert not [line for line in instructions if re.match(r"(ARG|ENV)\b.*(INDEX|TOKEN|PASSWORD|SECRET)", line)]
    for var in ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL"):
        assert re.search(rf"--mount=type=secret,id={var},env={var}", joined), var
    assert not re.search(r"chown\S*\s[^\n]*?/app\b(?!-)", joined) and "--chown" not in joined, "/app belongs to root"
    install = next(i for i, line in enumerate(instructions) if "./setup.sh" in line)
    user = next(i for i, line in enumerate(instructions) if line.startswith("USER "))
    assert user > install, "the install runs as root; the runtime user comes after it"
    assert re.search(r"\bEXTRAS= ", instructions[install]), "the image installs without the test extras"


def test_setup_sh_extras_switch(tmp_path: Path) -> None:
    """setup.sh installs .[test] by default (README, CI) and . with EXTRAS= (the image), through uv
    with the installed torch pinned and pip's index variables passed on; with INSTALLER=pip, or
    where uv cannot be installed or fails, through pip; any other INSTALLER is refused."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    fake = venv / "bin" / "python"
    log = tmp_path / "log"
    # a python that logs its arguments (and, for uv, the pin file and the index variables uv reads)
    fake.write_text(f"""#!/bin/sh
echo "$*" >> {log}
case "$*" in
  "-m pip install -q uv") [ -z "$FAIL_UV" ] || exit 1 ;;
  "-c from importlib.metadata"*) echo "torch==9.9.9+fake" ;;
  "-m uv pip install"*)
    pin=$(echo "$*" | sed 's/.*--constraint \\([^ ]*\\).*/\\1/')
    echo "pin: $(cat "$pin") index: $UV_INDEX_URL extra: $UV_EXTRA_INDEX_URL strategy: $UV_INDEX_STRATEGY" >> {log}
    [ -z "$FAIL_UVPROJ" ] || exit 1 ;;
esac
""")
    fake.chmod(0o755)
    base = {k: v for k, v in os.environ.items()
            if k not in ("EXTRAS", "INSTALLER", "TORCH_SPEC", "PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "UV_INDEX_URL",
                         "UV_EXTRA_INDEX_URL", "UV_INDEX_STRATEGY")} | {"VENV": str(venv)}
    uv = f"-m uv pip install --python {fake} -q --compile-bytecode --constraint PIN -e "
    pip = "-m pip install -q -e "
    cases = {"default": ({}, [uv + ".[test]"]), "image": ({"EXTRAS": ""}, [uv + "."]),
             "pip": ({"INSTALLER": "pip"}, [pip + ".[test]"]),
             "no uv": ({"FAIL_UV": "1"}, [pip + ".[test]"]),
             "uv fails": ({"FAIL_UVPROJ": "1"}, [uv + ".[test]", pip + ".[test]"])}
    for label, (extra, want) in cases.items():
        log.unlink(missing_ok=True)
        p = subprocess.run(["bash", str(REPO / "setup.sh")], env=base | extra, timeout=60, capture_output=True,
                           text=True)
        assert p.returncode == 0, (label, p.stderr)
        got = [re.sub(r"--constraint \S+", "--constraint PIN", line) for line in log.read_text().splitlines()
               if " -e " in line]
        assert got == want, label
        if label in ("no uv", "uv fails"):
            assert "installing the project with pip" in p.stderr or "installing it with pip" in p.stderr, label
        lines = log.read_text().splitlines()   # torch left uncompiled by pip, then compiled on all cores
        assert lines.index("-m pip install -q --no-compile torch==2.13.0") + 2 == lines.index("-m compileall -qq -j 0 ")
        assert lines.index("-m compileall -qq -j 0 ") < min(i for i, line in enumerate(lines) if " -e " in line)
    log.unlink()
    env = base | {"PIP_INDEX_URL": "https://mirror.example/simple", "PIP_EXTRA_INDEX_URL": "https://torch.example/cpu"}
    subprocess.run(["bash", str(REPO / "setup.sh")], env=env, check=True, timeout=60)
    said = [line for line in log.read_text().splitlines() if line.startswith("pin: ")]
    assert said == ["pin: torch==9.9.9+fake index: https://mirror.example/simple extra: https://torch.example/cpu "
                    "strategy: unsafe-best-match"]
    p = subprocess.run(["bash", str(REPO / "setup.sh")], env=base | {"INSTALLER": "UV"}, timeout=60,
                       capture_output=True, text=True)
    assert p.returncode == 2 and "INSTALLER must be uv or pip" in p.stderr
