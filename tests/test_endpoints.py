"""`run` refuses at once an --address or --tracking-uri where nothing listens (Ray and MLflow would retry for minutes)."""

from __future__ import annotations

import socket

import pytest

from orchestrator.cli import main
from store.endpoints import http_endpoint, ray_endpoint, unreachable


def test_endpoints_parse_the_forms_users_type() -> None:
    assert ray_endpoint("127.0.0.1:6379") == ("127.0.0.1", 6379)
    assert ray_endpoint("ray://head.example:10001") == ("head.example", 10001)
    assert ray_endpoint("auto") is None and ray_endpoint("local") is None and ray_endpoint("head") is None
    assert http_endpoint("http://127.0.0.1:5000") == ("127.0.0.1", 5000)
    assert http_endpoint("https://mlflow.example/") == ("mlflow.example", 443)
    assert http_endpoint("http://mlflow.example") == ("mlflow.example", 80)
    assert http_endpoint("sqlite:///x/mlflow.db") is None and http_endpoint("databricks") is None


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]      # closed again when the block ends: nothing listens there


def test_unreachable_says_why_and_a_listener_is_reachable() -> None:
    assert unreachable(("127.0.0.1", _closed_port())) == "connection refused"
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        assert unreachable(server.getsockname()) is None
    assert unreachable(None) is None


@pytest.mark.parametrize("flag,needle", [("--address", "no Ray cluster answers at 127.0.0.1:{port} (connection refused)"),
                                         ("--tracking-uri", "no MLflow server answers at http://127.0.0.1:{port} "
                                                            "(connection refused)")])
def test_run_refuses_a_dead_endpoint_at_once_and_writes_nothing(tmp_path, capsys, flag: str, needle: str) -> None:
    port = _closed_port()
    value = f"127.0.0.1:{port}" if flag == "--address" else f"http://127.0.0.1:{port}"
    root = tmp_path / "root"
    assert main(["run", "--profile", "smoke", "--study", "act3", "--root", str(root), flag, value]) == 1
    assert needle.format(port=port) in capsys.readouterr().err
    assert not root.exists()
