"""The Parquet result dataset: schema, round trip, committed keys, concurrent readers."""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from store.layout import Layout
from store.results import (
    COLUMNS,
    RESULT_SCHEMA,
    committed_index,
    committed_keys,
    is_committed,
    read_results,
    read_table,
    write_result,
)

T0 = datetime(2026, 1, 2, 3, 4, 5, 678901, tzinfo=UTC)
PROV = {
    "profile": "smoke",
    "config_hash": "c0ffee",
    "code_version": "abc1234",
    "started_at": T0,
    "finished_at": T0 + timedelta(seconds=90),
    "wall_s": 90.0,
    "host": "node-1",
}


def test_schema_columns_and_nullability() -> None:
    assert COLUMNS[:3] == ("key", "study", "stage")
    required = {f.name for f in RESULT_SCHEMA if not f.nullable}
    assert required == {"key", "study", "stage", "metric", "value"}
    assert RESULT_SCHEMA.field("started_at").type == pa.timestamp("us", tz="UTC")
    assert RESULT_SCHEMA.field("horizon").type == pa.int64()
    assert len(COLUMNS) == 27
    assert RESULT_SCHEMA.field("step_s").type == RESULT_SCHEMA.field("steps_wall_s").type == pa.float64()


def test_round_trip_with_nulls(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    rows = [
        {"env": "Ant-v4", "rung": "F", "seed": 0, "protocol": "cutoff", "tier": "fast",
         "horizon": k, "metric": "mse_model", "value": 0.1 * k}
        for k in (1, 2)
    ] + [{"metric": "zoh_skill", "value": float("nan")}]  # fmt: skip
    path = write_result(layout, "act1", "evaluate", "k-eval", rows, PROV)
    assert path == tmp_path / "results" / "study=act1" / "stage=evaluate" / "k-eval.parquet"
    assert pq.read_schema(path) == RESULT_SCHEMA  # the file itself carries the schema
    df = read_results(layout)
    assert list(df.columns) == list(COLUMNS)
    assert len(df) == 3
    assert set(df["key"]) == {"k-eval"} and set(df["study"]) == {"act1"}
    assert set(df["stage"]) == {"evaluate"}
    assert list(df["horizon"][:2]) == [1, 2] and pd.isna(df["horizon"][2])
    assert str(df["horizon"].dtype) == "Int64"
    assert pd.isna(df["env"][2]) and pd.isna(df["world"][0])
    assert df["value"][1] == pytest.approx(0.2) and pd.isna(df["value"][2])  # NaN kept
    assert (df["profile"] == "smoke").all() and (df["wall_s"] == 90.0).all()
    assert df["started_at"][0] == pd.Timestamp(T0)
    assert str(df["finished_at"].dt.tz) == "UTC"


def test_timestamp_inputs(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    cest = timezone(timedelta(hours=2))
    prov = {"started_at": "2026-01-02T05:04:05+02:00", "finished_at": T0.timestamp()}
    write_result(layout, "act1", "probe", "k1", [{"metric": "m", "value": 1}], prov)
    write_result(
        layout, "act1", "probe", "k2", [{"metric": "m", "value": 1}],
        {"started_at": T0.astimezone(cest), "finished_at": T0.replace(tzinfo=None)},
    )  # fmt: skip
    df = read_results(layout).sort_values("key")
    assert (df["started_at"] == pd.Timestamp(T0).floor("s")).tolist() == [True, False]
    assert df["started_at"].iloc[1] == pd.Timestamp(T0)
    assert (df["finished_at"] == pd.Timestamp(T0)).all()


def test_zero_rows_still_commits(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    path = write_result(layout, "act2", "collect", "k-empty", [], PROV)
    assert path.is_file() and pq.read_metadata(path).num_rows == 0
    assert committed_keys(layout) == {"k-empty"}
    assert is_committed(layout, "act2", "collect", "k-empty")
    df = read_results(layout)
    assert df.empty and list(df.columns) == list(COLUMNS)


def test_validation_writes_nothing(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    bad = [
        ([{"metric": "m", "value": 1.0, "colour": "red"}], {}),  # unknown column
        ([{"metric": "m", "value": 1.0}], {"user": "me"}),  # unknown provenance
        ([{"metric": None, "value": 1.0}], {}),  # required null
        ([{"metric": "m"}], {}),  # required missing
        ([{"metric": "m", "value": "1.0"}], {}),  # not a number
        ([{"metric": "m", "value": 1.0, "seed": 1.5}], {}),  # not an integer
        ([{"metric": "m", "value": 1.0, "study": "act2"}], {}),  # conflicts with the job
    ]
    for rows, prov in bad:
        with pytest.raises(ValueError):
            write_result(layout, "act1", "train", "k", rows, prov)
    for study, stage, key in [("a/b", "train", "k"), ("act1", "x=y", "k"), ("act1", "t", ".k")]:
        with pytest.raises(ValueError):
            write_result(layout, study, stage, key, [], {})
    assert committed_keys(layout) == set()
    assert not list(tmp_path.rglob("*.parquet")) and not list(tmp_path.rglob(".*"))


def test_rewrite_replaces(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    write_result(layout, "act1", "train", "k", [{"metric": "m", "value": 1.0}])
    write_result(layout, "act1", "train", "k", [{"metric": "m", "value": 2.0}])
    assert read_results(layout)["value"].tolist() == [2.0]


def test_filters_and_partitions(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    for study, stage, key, env in [
        ("act1", "evaluate", "a", "Ant-v4"),
        ("act1", "probe", "b", "Walker2d-v4"),
        ("act2", "evaluate", "c", "Ant-v4"),
        ("act2", "control", "d", None),
    ]:
        rows = [{"env": env, "metric": "m", "value": float(i), "seed": i} for i in range(3)]
        write_result(layout, study, stage, key, rows, PROV)
    assert committed_keys(layout) == {"a", "b", "c", "d"}
    assert committed_keys(layout, study="act1") == {"a", "b"}
    assert committed_keys(layout, stage="evaluate") == {"a", "c"}
    assert committed_index(layout)["d"] == ("act2", "control")
    assert set(read_results(layout, study="act1")["key"]) == {"a", "b"}
    assert set(read_results(layout, study="act2", stage="control")["key"]) == {"d"}
    assert set(read_results(layout, stage="evaluate")["key"]) == {"a", "c"}
    assert set(read_results(layout, filters={"env": "Ant-v4"})["key"]) == {"a", "c"}
    assert set(read_results(layout, filters={"env": None})["key"]) == {"d"}
    df = read_results(layout, filters={"seed": [0, 2], "study": "act1"})
    assert sorted(df["seed"].tolist()) == [0, 0, 2, 2]
    assert list(read_table(layout, columns=["key", "value"]).schema.names) == ["key", "value"]
    with pytest.raises(ValueError):
        read_results(layout, filters={"nope": 1})
    assert read_results(Layout(tmp_path / "empty")).empty
    assert read_results(layout, study="act3").empty


def test_temp_and_garbage_files_are_ignored(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    path = write_result(layout, "act1", "train", "k", [{"metric": "m", "value": 1.0}])
    (path.parent / ".other.parquet.tmp-999999-abcd").write_bytes(b"PAR1 not parquet")
    (path.parent / "_SUCCESS").write_bytes(b"")
    assert committed_keys(layout) == {"k"}
    assert len(read_results(layout)) == 1
    assert len(read_results(layout, study="act1", stage="train")) == 1


def test_committed_keys_is_fast(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    for study in ("act1", "act2"):
        for stage in ("train", "evaluate"):
            part = layout.result_path(study, stage, "x").parent
            part.mkdir(parents=True)
            for i in range(300):
                (part / f"{study}-{stage}-{i:04d}.parquet").touch()  # names only, never read
    start = time.perf_counter()
    keys = committed_keys(layout)
    elapsed = time.perf_counter() - start
    assert len(keys) == 1200
    assert elapsed < 0.5


def _writer(root: str, n: int) -> None:
    layout = Layout(Path(root))
    for i in range(n):
        rows = [{"metric": "mse_model", "horizon": h, "value": float(i)} for h in range(1, 51)]
        write_result(layout, "act1", "evaluate" if i % 2 else "probe", f"key{i:04d}", rows, PROV)


def test_concurrent_read_while_writing(tmp_path: Path) -> None:
    """A writer process commits many files (plus one key replaced again and again in a
    thread) while this process reads in a loop: no exception, only whole files."""
    layout = Layout(tmp_path)
    n = 150
    proc = mp.get_context("spawn").Process(target=_writer, args=(str(tmp_path), n))
    stop = threading.Event()

    def replace_loop() -> None:
        i = 0
        while not stop.is_set():
            rows = [{"metric": "m", "value": float(i)}] * 10
            write_result(layout, "act1", "probe", "hot", rows, PROV)
            i += 1

    thread = threading.Thread(target=replace_loop)
    thread.start()
    proc.start()
    reads, last = 0, 0
    try:
        while proc.is_alive() or reads < 3:
            df = read_results(layout)
            seen = df[df["key"] != "hot"]
            counts = seen.groupby("key").size()
            assert (counts == 50).all()  # never a partial file
            assert len(seen) >= last  # commits only grow
            last = len(seen)
            assert (df[df["key"] == "hot"].groupby("key").size() == 10).all()
            committed_keys(layout)
            reads += 1
    finally:
        stop.set()
        thread.join()
        proc.join(120)
    assert proc.exitcode == 0
    assert reads > 3
    assert len(committed_keys(layout)) == n + 1
    assert len(read_results(layout)) == n * 50 + 10
