"""Damage is detected, not trusted: checksums at commit, checks, quarantine, recompute."""

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pandas as pd
import pytest
from conftest import copy_root, run_here

from store.integrity import artifact_folder, check_job, checksum_folder, quarantine
from store.layout import Layout
from store.results import DamagedResultWarning, committed_keys, read_results, write_result

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver (no Ray: not the subject)
VALUES = ["key", "study", "stage", "world", "schedule", "rung", "seed", "protocol", "horizon", "metric", "value"]


def cli(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                       timeout=900, env=ENV)
    if check and p.returncode != 0:
        raise AssertionError(f"asyncwm {' '.join(args)} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def commit(layout, key, stage="train", files=None):
    folder = artifact_folder(layout, stage, key)
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in (files or {"best.safetensors": b"x" * 100, "ckpt/step.bin": b"y" * 10}).items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    return write_result(layout, "act3", stage, key, [{"metric": "loss", "value": 1.5}],
                        artifacts=checksum_folder(folder))


def test_commit_records_checksums_and_checks_find_damage(tmp_path):
    layout = Layout(tmp_path)
    commit(layout, "k1", files={"best.safetensors": b"x" * 100, "job.log": b"log", ".tmp-1": b"t"})
    (artifact_folder(layout, "train", "k1") / "job.log").write_text("appended after the commit")
    assert check_job(layout, "act3", "train", "k1", full=True) is None   # logs and dot files are not recorded
    best = artifact_folder(layout, "train", "k1") / "best.safetensors"
    best.write_bytes(b"z" * 100)                                          # same size: only the hash sees it
    assert check_job(layout, "act3", "train", "k1") is None
    assert "sha256" in check_job(layout, "act3", "train", "k1", full=True).problems[0]
    best.write_bytes(b"garbage")
    assert "7 bytes, 100 recorded" in check_job(layout, "act3", "train", "k1").problems[0]
    best.unlink()
    assert "missing artifact" in check_job(layout, "act3", "train", "k1").problems[0]
    result = commit(layout, "k2")
    result.write_bytes(result.read_bytes()[:-30])                         # truncated result file
    damage = check_job(layout, "act3", "train", "k2")
    assert "unreadable result file" in damage.problems[0]
    target = Path(quarantine(layout, [damage]))   # a local root: its absolute path
    assert not result.exists() and not artifact_folder(layout, "train", "k2").exists()
    assert (target / "results" / "study=act3" / "stage=train" / "k2.parquet").is_file()
    assert (target / "artifacts" / "train" / "k2" / "ckpt" / "step.bin").read_bytes() == b"y" * 10
    assert json.loads((target / "reasons.json").read_text())[0]["key"] == "k2"


def test_readers_skip_a_damaged_file(tmp_path):
    layout = Layout(tmp_path)
    commit(layout, "good")
    bad = commit(layout, "bad")
    bad.write_bytes(bad.read_bytes()[:50])
    with pytest.warns(DamagedResultWarning, match="bad.parquet"):
        df = read_results(layout)
    assert list(df["key"]) == ["good"]
    with pytest.warns(DamagedResultWarning):
        assert list(read_results(layout, study="act3", stage="train", columns=["key"])["key"]) == ["good"]
    bad.unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_results(layout)) == 1


def _rows(root: Path, keys=None) -> pd.DataFrame:
    df = read_results(Layout(root))[VALUES]
    if keys is not None:
        df = df[df["key"].isin(keys)]
    return df.sort_values(["key", "metric", "protocol", "horizon"], na_position="first").reset_index(drop=True)


def test_damaged_and_invalidated_jobs_are_set_aside_and_recomputed_in_one_run(tmp_path, smoke_act3):
    """Damage found by `verify` and a cell removed by `asyncwm invalidate` are recomputed by one `run`,
    with the same numbers; MLflow has one FINISHED run per key again."""
    root = copy_root(smoke_act3[0], tmp_path / "root")   # conftest: the smoke act3 grid, finished through the CLI
    before = _rows(root)
    jobs = json.loads(cli("plan", "--root", str(root), "--json").stdout)["jobs"]
    # the cell `invalidate` removes below: one toy_data, its 3 trainings and 3 probes
    cell = {"world": "reveal", "schedule": "periodic", "seed": 0}
    removed = {j["key"] for j in jobs if all(j["cell"][k] == v for k, v in cell.items())}
    assert len(removed) == 7 and len(jobs) == 84
    probes = [j for j in jobs if j["stage"] == "probe" and j["key"] not in removed]
    p1, p2, p3 = probes[0], probes[1], probes[2]
    t2, t3 = p2["deps"]["model"][1], p3["deps"]["model"][1]
    res = lambda stage, key: root / "results" / "study=act3" / f"stage={stage}" / f"{key}.parquet"  # noqa: E731
    ckpt = lambda key: root / "artifacts" / "train" / key / "best.safetensors"  # noqa: E731
    res("probe", p1["key"]).write_bytes(res("probe", p1["key"]).read_bytes()[:-40])   # truncated result
    ckpt(t2).write_bytes(b"garbage")                                                  # other size
    size = ckpt(t3).stat().st_size
    ckpt(t3).write_bytes(b"\0" * size)                                                # same size: hash only
    res("probe", p3["key"]).write_bytes(b"not parquet")                               # so t3 is an input
    damaged = {p1["key"], t2, t3, p3["key"]}

    p = cli("verify", "--root", str(root), "--dry-run", check=False)
    assert p.returncode == 1 and "4 damaged" in p.stdout
    assert all(k[:12] in p.stdout for k in damaged) and res("probe", p1["key"]).exists()
    # one stage only: the two damaged checkpoints of the 36 trainings, not the probes
    p = cli("verify", "--root", str(root), "--study", "act3", "--stage", "train", "--dry-run", check=False)
    assert p.returncode == 1 and "verified 36 committed jobs of study act3 stage train" in p.stdout
    assert "2 damaged" in p.stdout and t2[:12] in p.stdout and t3[:12] in p.stdout and p1["key"][:12] not in p.stdout
    p = cli("verify", "--root", str(root), "--study", "all", "--stage", "toy_data")
    assert p.stdout.strip().endswith("all intact") and "verified 12 committed jobs of stage toy_data" in p.stdout

    assert not damaged & removed
    p = cli("invalidate", "--root", str(root), "--study", "act3", "--stage", "toy_data", "--filter", "world=reveal",
            "--filter", "schedule=periodic", "--filter", "seed=0", "--yes")
    assert "removing 7 committed results" in p.stdout
    assert committed_keys(Layout(root)) == {j["key"] for j in jobs} - removed   # the dependents went, nothing else
    # MLflow mirrors the store: the removed jobs' runs no longer say FINISHED
    assert "MLflow: 7 FINISHED runs of these jobs marked KILLED (tag asyncwm.retired=invalidated)" in p.stdout
    runs = mlflow_runs(root)
    assert {k for k, st in runs.items() if ("FINISHED", None) in st} == {j["key"] for j in jobs} - removed
    assert all(runs[k] == [("KILLED", "invalidated")] for k in removed)

    p = run_here("run", "--root", str(root), env=ENV)
    for key in damaged:
        assert f"damaged {key[:12]}" in p.stderr
    assert "11 ran" in p.stderr                                            # 4 damaged + 7 invalidated
    assert "Traceback" not in p.stderr
    (quarantined,) = (root / "quarantine").iterdir()
    assert (quarantined / "artifacts" / "train" / t2 / "best.safetensors").read_bytes() == b"garbage"
    assert (quarantined / "results" / "study=act3" / "stage=probe" / f"{p1['key']}.parquet").is_file()
    after = _rows(root)
    pd.testing.assert_frame_equal(after, before)                          # the same numbers, recomputed
    runs = mlflow_runs(root)                                              # one FINISHED run per key again
    assert set(runs) == {j["key"] for j in jobs}
    assert all([st for st, _ in v].count("FINISHED") == 1 for v in runs.values())
    assert cli("verify", "--root", str(root)).stdout.strip().endswith("all intact")

    # status makes the cheap check: a truncated result is set aside and counted as pending
    res("probe", p1["key"]).write_bytes(res("probe", p1["key"]).read_bytes()[:-40])
    p = cli("status", "--root", str(root))
    assert f"damaged {p1['key'][:12]}" in p.stderr and "Traceback" not in p.stderr
    assert len(list((root / "quarantine").iterdir())) == 2
    plan = json.loads(cli("plan", "--root", str(root), "--json").stdout)
    assert plan["states"] == {"done": 83, "pending": 1}


def mlflow_runs(root) -> dict[str, list[tuple[str, str | None]]]:
    """key -> [(status, asyncwm.retired tag)] of every run of the root's act3 experiment."""
    from mlflow import MlflowClient
    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlflow.db")
    exp = client.get_experiment_by_name("asyncwm-act3")
    out: dict = {}
    for r in client.search_runs([exp.experiment_id], max_results=1000):
        out.setdefault(r.data.tags["asyncwm.key"], []).append((r.info.status, r.data.tags.get("asyncwm.retired")))
    return out
