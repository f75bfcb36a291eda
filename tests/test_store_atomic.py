"""Atomic writes: a reader never sees a partial file, leftovers are cleaned up."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import pytest

from store.atomic import atomic_write, atomic_write_bytes, atomic_write_text, clean_temp_files
from store.layout import Layout
from store.results import committed_keys, read_results, write_result


def _temps(directory: Path) -> list[Path]:
    return sorted(directory.rglob(".*.tmp-*"))


def test_write_bytes_and_text(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "a.bin"
    atomic_write_bytes(target, b"hello")
    assert target.read_bytes() == b"hello"
    atomic_write_text(target, "über")
    assert target.read_text(encoding="utf-8") == "über"
    assert _temps(tmp_path) == []


def test_exception_inside_leaves_no_file(tmp_path: Path) -> None:
    target = tmp_path / "a.parquet"
    with pytest.raises(RuntimeError), atomic_write(target) as fh:
        fh.write(b"partial")
        assert len(_temps(tmp_path)) == 1  # the data is in a hidden temp file
        raise RuntimeError("killed between write and rename")
    assert not target.exists()
    assert _temps(tmp_path) == []


def test_exception_keeps_previous_version(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    atomic_write_text(target, "old")
    with pytest.raises(KeyboardInterrupt), atomic_write(target, "w") as fh:
        fh.write("new but partial")
        raise KeyboardInterrupt
    assert target.read_text() == "old"


def test_bad_mode(tmp_path: Path) -> None:
    with pytest.raises(ValueError), atomic_write(tmp_path / "x", "a"):
        pass


def _write_then_die(path: str) -> None:
    with atomic_write(path) as fh:
        fh.write(b"PAR1 half a parquet file")
        fh.flush()
        os.kill(os.getpid(), signal.SIGKILL)  # dies between temp write and rename


def test_killed_writer_leaves_only_temp_and_cleanup_removes_it(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    write_result(layout, "act1", "train", "good", [{"metric": "m", "value": 1.0}])
    partition = layout.result_path("act1", "train", "good").parent
    victim = partition / "victim.parquet"
    proc = mp.get_context("spawn").Process(target=_write_then_die, args=(str(victim),))
    proc.start()
    proc.join(60)
    assert proc.exitcode == -signal.SIGKILL
    assert not victim.exists()
    leftovers = _temps(partition)
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".victim.parquet.tmp-")
    # Readers see only the committed file, not the half-written one.
    assert committed_keys(layout) == {"good"}
    assert list(read_results(layout)["key"]) == ["good"]
    # The writer's pid is dead, so cleanup removes the file whatever its age.
    removed = clean_temp_files(layout.results_dir, older_than_s=3600)
    assert removed == leftovers
    assert _temps(tmp_path) == []


def test_cleanup_keeps_fresh_temp_of_live_writer(tmp_path: Path) -> None:
    live = tmp_path / f".a.parquet.tmp-{os.getpid()}-deadbeef"
    live.write_bytes(b"in progress")
    other = tmp_path / "notes.tmp-1-x"  # not one of ours (no leading dot)
    other.write_bytes(b"")
    assert clean_temp_files(tmp_path, older_than_s=3600) == []
    assert live.exists() and other.exists()
    # A stale one (older than the limit) goes even if its pid is alive.
    old = time.time() - 7200
    os.utime(live, (old, old))
    assert clean_temp_files(tmp_path, older_than_s=3600) == [live]
    assert other.exists()


def test_cleanup_of_missing_dir(tmp_path: Path) -> None:
    assert clean_temp_files(tmp_path / "nope") == []
