"""docker/: the compose file keeps services on 127.0.0.1, scales workers, shares the store; the
image installs through setup.sh. No Docker engine needed (`docker-compose config` only parses)."""

from __future__ import annotations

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
    assert {"8265", "6379", "5000"} <= ports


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
