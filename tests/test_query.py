"""`asyncwm query` against a real sqlite MLflow DB written by `JobRun` (as the workers write it)."""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import socket
import threading
from pathlib import Path

import pytest

from orchestrator.query import QUERY_STUDIES, add_query_parser, cmd_query, parse_filters
from store.layout import Layout
from store.tracking import JobRun, init_tracking

# (key, stage, rung, seed, final status, peak_separation or None)
RUNS: list[tuple[str, str, str, int, str, float | None]] = [
    ("k-train-F-0", "train", "F", 0, "FINISHED", None),
    ("k-probe-F-0", "probe", "F", 0, "FINISHED", 0.50),
    ("k-probe-F-1", "probe", "F", 1, "FINISHED", 0.75),
    ("k-probe-F-2", "probe", "F", 2, "FAILED", None),
    ("k-probe-F-10", "probe", "F", 10, "RUNNING", None),
    ("k-probe-Fb-0", "probe", "F-blind", 0, "FINISHED", 0.01),
    ("k-probe-A-0", "probe", "A-ZOH", 0, "FINISHED", 0.02),
]


def _name(stage: str, rung: str, seed: int) -> str:
    return f"{stage} world=reveal schedule=jitter50 rung={rung} seed={seed}"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    layout = Layout(tmp_path_factory.mktemp("query")).ensure()
    ids = init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act1", "act3"])
    for key, stage, rung, seed, status, sep in RUNS:
        tags = {"study": "act3", "stage": stage, "profile": "smoke", "world": "reveal", "schedule": "jitter50",
                "rung": rung, "seed": str(seed)}
        run = JobRun.start(layout.mlflow_uri, ids["act3"], key, _name(stage, rung, seed), tags)
        if sep is not None:
            run.log_metrics({"peak_separation": sep, "target_separation.cutoff": 2 * sep})
        if stage == "train":
            run.log_metrics({"best_val_loss": 0.125})
        if status != "RUNNING":
            run.finish(status, error="RuntimeError: boom" if status == "FAILED" else None)
    # A FINISHED act1 run with rung F: a study filter must keep it out.
    run = JobRun.start(layout.mlflow_uri, ids["act1"], "k-act1", "train env=Ant-v4 rung=F seed=0",
                       {"study": "act1", "stage": "train", "env": "Ant-v4", "rung": "F", "seed": "0"})
    run.log_metrics({"transition_mse.fast": math.nan})   # logged, but undefined
    run.finish("FINISHED")
    return layout.root


def query(*argv: str) -> int:
    ap = argparse.ArgumentParser(prog="asyncwm")
    add_query_parser(ap.add_subparsers(dest="cmd", required=True))
    return cmd_query(ap.parse_args(["query", *argv]))


def test_csv_one_row_per_finished_run_of_the_rung(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = query("--root", str(root), "--study", "act3", "--filter", "rung=F", "--metric", "peak_separation",
               "--format", "csv")
    out = capsys.readouterr().out
    assert rc == 0
    rows = list(csv.DictReader(io.StringIO(out)))
    want = {_name(s, r, n) for _, s, r, n, st, _ in RUNS if r == "F" and st == "FINISHED"}
    assert len(rows) == len(want) == 3
    assert {r["run_name"] for r in rows} == want
    assert list(rows[0]) == ["run_name", "key", "study", "stage", "env", "world", "schedule", "rung", "seed",
                             "eval_seed", "arm", "status", "peak_separation"]
    assert all(r["rung"] == "F" and r["status"] == "FINISHED" and r["study"] == "act3" for r in rows)
    by_key = {r["key"]: r for r in rows}
    assert float(by_key["k-probe-F-1"]["peak_separation"]) == 0.75
    assert by_key["k-train-F-0"]["peak_separation"] == ""        # the train run has no such metric
    # Sorted by stage, then seed numerically.
    assert [r["key"] for r in rows] == ["k-probe-F-0", "k-probe-F-1", "k-train-F-0"]


def test_json_status_any_and_stage(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = query("--root", str(root), "--study", "act3", "--stage", "probe", "--filter", "rung=F",
               "--metric", "peak_separation", "--status", "any", "--format", "json")
    assert rc == 0
    records = json.loads(capsys.readouterr().out)
    assert [r["key"] for r in records] == ["k-probe-F-0", "k-probe-F-1", "k-probe-F-2", "k-probe-F-10"]
    assert [r["status"] for r in records] == ["FINISHED", "FINISHED", "FAILED", "RUNNING"]
    assert records[1]["seed"] == 1 and records[1]["peak_separation"] == 0.75
    assert records[2]["peak_separation"] is None and records[2]["env"] is None


def test_status_failed_and_multiple_filters(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert query("--root", str(root), "--status", "failed", "--format", "json") == 0
    assert [r["key"] for r in json.loads(capsys.readouterr().out)] == ["k-probe-F-2"]
    assert query("--root", str(root), "--filter", "rung=F", "seed=0", "--format", "json") == 0
    keys = {r["key"] for r in json.loads(capsys.readouterr().out)}
    assert keys == {"k-probe-F-0", "k-train-F-0", "k-act1"}      # every study by default


def test_table_hides_empty_cell_columns(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = query("--root", str(root), "--study", "act3", "--filter", "rung=F-blind", "--metric", "peak_separation")
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[0].split()
    assert header[:3] == ["run_name", "key", "study"] and "peak_separation" in header
    assert "env" not in header and "arm" not in header and "rung" in header
    assert len(lines) == 2 and "k-probe-Fb-0" in lines[1] and "0.01" in lines[1]


def test_metric_all_and_no_match(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert query("--root", str(root), "--study", "act3", "--stage", "train", "--metric", "all",
                 "--format", "csv") == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(rows) == 1 and float(rows[0]["best_val_loss"]) == 0.125
    # A metric name also selects its dotted variants (the probe logs peak_separation.<protocol>).
    assert query("--root", str(root), "--study", "act3", "--filter", "rung=A-ZOH", "--metric", "target_separation",
                 "--format", "csv") == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(rows) == 1 and float(rows[0]["target_separation.cutoff"]) == 0.04 and "target_separation" not in rows[0]
    assert query("--root", str(root), "--study", "act2", "--format", "csv") == 0     # no such experiment
    assert capsys.readouterr().out.strip().split(",")[0] == "run_name"
    assert query("--root", str(root), "--study", "act2") == 0
    assert "no runs match" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--study", "act9"], ", ".join(QUERY_STUDIES)),
        (["--filter", "rung"], "expected KEY=VALUE"),
        (["--filter", "=F"], "expected KEY=VALUE"),
        (["--filter", "colour=red"], "env, world, schedule, rung, seed, eval_seed, arm, stage"),
        (["--filter", "rung=G"], "A-ZOH, F-blind, F"),
        (["--filter", "seed=x"], "non-negative integer"),
        (["--filter", "rung=F", "rung=A-ZOH"], "conflicting"),
        (["--stage", "fit"], "toy_data"),
        (["--status", "done"], "FINISHED, FAILED, KILLED, RUNNING, any"),
        (["--format", "xml"], "table, csv, json"),
        (["--profile", "huge"], "smoke"),
    ],
)
def test_bad_input_exits_2(root: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str) -> None:
    assert query("--root", str(root), *argv) == 2
    err = capsys.readouterr().err
    assert "asyncwm query: error:" in err and needle in err


def test_missing_database_exits_1_and_creates_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A root where nothing ran exits 1, as `status` and `report` do; bad arguments exit 2."""
    assert query("--root", str(tmp_path / "nowhere")) == 1
    assert "no MLflow database" in capsys.readouterr().err
    assert not (tmp_path / "nowhere").exists()
    assert query("--tracking-uri", f"sqlite:///{tmp_path}/x.db") == 1
    assert not (tmp_path / "x.db").exists()


def test_unreachable_server_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    """A tracking server nobody answers on (port 9, discard): the store is unavailable, not the input bad.
    It is found by a TCP connect first, not after MLflow's HTTP retries (about 4 minutes)."""
    assert query("--tracking-uri", "http://127.0.0.1:9") == 1
    err = capsys.readouterr().err
    assert "asyncwm query: error: no MLflow server answers at http://127.0.0.1:9" in err and "Traceback" not in err


def test_a_server_that_takes_the_connection_but_no_request_exits_1(monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Past the TCP check (something listens, but closes every connection): MLflow's own error, redacted."""
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "2")
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]

    def refuse() -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = server.accept()
                conn.close()

    threading.Thread(target=refuse, daemon=True).start()
    try:
        assert query("--tracking-uri", f"http://127.0.0.1:{port}") == 1
    finally:
        server.close()
    err = capsys.readouterr().err
    assert f"asyncwm query: error: cannot query http://127.0.0.1:{port}" in err and "Traceback" not in err


def test_a_metric_no_selected_run_has_is_named(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A misspelt metric would be an empty column like missing data: a warning names it and what there is."""
    assert query("--root", str(root), "--study", "act3", "--stage", "probe", "--metric", "peak_separaton",
                 "peak_separation", "--format", "csv") == 0
    out, err = capsys.readouterr()
    rows = list(csv.DictReader(io.StringIO(out)))
    assert rows and all(r["peak_separaton"] == "" for r in rows) and any(r["peak_separation"] for r in rows)
    assert "warning: no selected run has metric peak_separaton; metrics of these runs: peak_separation, " \
           "target_separation.cutoff" in err
    # a metric some selected runs have (the probes' separation, not the trainings') is no warning
    assert query("--root", str(root), "--study", "act3", "--metric", "peak_separation", "--format", "csv") == 0
    assert "warning" not in capsys.readouterr().err


def test_a_metric_logged_only_as_nan_is_not_called_absent(root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert query("--root", str(root), "--study", "act1", "--metric", "transition_mse", "--format", "csv") == 0
    out, err = capsys.readouterr()
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == 1 and rows[0]["transition_mse.fast"] == ""
    assert "warning" not in err
    assert "note: no selected run has a value for metric transition_mse.fast: where logged, it is NaN" in err


def test_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        query("--help")
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for option in ("--study", "--stage", "--filter", "--metric", "--status", "--format", "--tracking-uri", "--root"):
        assert option in text


def test_parse_filters() -> None:
    assert parse_filters(["rung=F", "seed=0", "params.spec.train.epochs=2"], stage="probe") == {
        "stage": "probe", "rung": "F", "seed": "0", "params.spec.train.epochs": "2"}
    with pytest.raises(ValueError, match="conflicting"):
        parse_filters(["stage=train"], stage="probe")


def test_cli_refuses_an_unknown_profile_and_takes_a_profile_file(root: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Through `asyncwm query` (the CLI entry point), not only the query module: a profile name that
    is neither built in nor a file is bad input; a profile file only names the default root."""
    from orchestrator.cli import main
    assert main(["query", "--root", str(root), "--profile", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert "asyncwm query: error:" in err and "nosuch" in err and "smoke" in err
    own = tmp_path / "mine.yaml"
    own.write_text("base: smoke\n", encoding="utf-8")
    assert main(["query", "--root", str(root), "--profile", str(own), "--format", "csv"]) == 0
    assert capsys.readouterr().out.startswith("run_name,")
