"""Atomic writes: a reader never sees a partial file, leftovers are cleaned up."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from jobs.models.checkpoint import load_tensors, save_tensors
from jobs.sensing.dataset import Dataset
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


def _dataset(n: int) -> Dataset:
    return Dataset(np.zeros((n, 5, 2), np.float32), np.zeros((n, 4, 1), np.float32), np.full(n, 4, np.int64),
                   np.array([1, 2], np.int64), ("fast", "slow"), np.ones((n, 5, 2), bool), {"m": 1})


def test_dataset_saves_as_one_unit_with_meta_json_as_commit_marker(tmp_path: Path) -> None:
    import hashlib
    import json

    d = tmp_path / "ds"
    _dataset(3).save(d)
    meta = json.loads((d / "meta.json").read_text())
    data = (d / "arrays.safetensors").read_bytes()
    assert meta["arrays"] == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert Dataset.load(d).n_episodes == 3 and _temps(tmp_path) == []
    # arrays of another save under an older marker: refused, not silently mixed
    _dataset(4).save(tmp_path / "other")
    (d / "arrays.safetensors").write_bytes((tmp_path / "other" / "arrays.safetensors").read_bytes())
    with pytest.raises(ValueError, match="meta.json"):
        Dataset.load(d)
    # a dataset written before the marker carried a size still loads
    (d / "meta.json").write_text(json.dumps({"tiers": meta["tiers"], "meta": meta["meta"]}))
    assert Dataset.load(d).n_episodes == 4


def test_checkpoint_writer_uses_unique_temp_names(tmp_path: Path) -> None:
    path = tmp_path / "best.safetensors"
    squatter = tmp_path / ".best.safetensors.tmp"  # the fixed temp name a concurrent writer once shared
    squatter.write_bytes(b"another writer's half file")
    save_tensors(path, {"w": torch.ones(2)}, {"epoch": 1})
    tensors, meta = load_tensors(path)
    assert meta == {"epoch": 1} and torch.equal(tensors["w"], torch.ones(2))
    assert squatter.read_bytes() == b"another writer's half file" and _temps(tmp_path) == []


def test_loaded_checkpoint_tensors_do_not_depend_on_the_file_afterwards(tmp_path: Path) -> None:
    """A checkpoint's tensors own their memory: the file truncated (a full or remounted file
    system, another writer) after loading leaves them intact. Memory-mapped tensors, as
    `safe_open` gives, die with SIGBUS on first touch here; so this runs in a child process."""
    import subprocess
    import sys
    code = (
        "import os, sys, torch\n"
        "from pathlib import Path\n"
        "from jobs.models.checkpoint import load_tensors, save_tensors\n"
        "p = Path(sys.argv[1])\n"
        "w = torch.arange(1_000_000, dtype=torch.float32)\n"
        "save_tensors(p, {'w': w}, {'epoch': 3})\n"
        "tensors, meta = load_tensors(p)\n"
        "os.truncate(p, 0)\n"
        "assert torch.equal(tensors['w'], w) and meta == {'epoch': 3}\n"
        "print('intact')\n")
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "epoch.safetensors")], capture_output=True,
                       text=True, cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "intact", (p.returncode, p.stderr[-2000:])
