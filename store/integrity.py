"""Damage detection for committed jobs: artifact checksums, checks, and the quarantine.

A commit records ``{relative path: [sha256, size]}`` of the files in the job's artifact folder
(:func:`checksum_folder`; names starting with '.' and ``*.log`` files are not recorded) in its
result file's schema metadata (:data:`store.results.ARTIFACTS_KEY`). :func:`check_job` lists
what is wrong with one committed job: a result file that cannot be read, a recorded artifact
that is missing or has another size (cheap: a footer read and one listing of the job's folder) and,
with ``full=True``, another sha256 or a row group that cannot be read. :func:`quarantine` moves a
damaged job's result file and artifact folder to ``<root>/quarantine/<UTC time>-<pid>/`` under
the same relative paths, with ``reasons.json``; nothing is ever deleted. Results committed
before checksums were recorded are checked for readability only. Every check and move goes
through the root's filesystem (:mod:`store.fs`), so a URI root (``s3://…``) is checked and
quarantined in the bucket itself, exactly as a local root is on disk; only this node's cached copy
of a set-aside job's artifacts is dropped (:meth:`store.layout.Layout.forget_artifacts`).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from store.fs import StoreFS
from store.layout import Layout
from store.results import ARTIFACTS_KEY, check_name

_CHUNK = 1 << 20


@dataclass(frozen=True)
class Damage:
    """What is wrong with one committed job (``problems`` name the files)."""

    study: str
    stage: str
    key: str
    problems: tuple[str, ...]


def artifact_folder(layout: Layout, stage: str, key: str) -> Path:
    """``<root>/artifacts/<stage>/<key>`` (on a URI root: this node's cached copy); never created."""
    return layout.root / "artifacts" / check_name("stage", stage) / check_name("key", key)


def sha256_file(path: Path) -> str:
    with open(path, "rb") as fh:
        return _sha256_stream(fh)


def _recorded_files(folder: Path) -> list[Path]:
    """The files a commit records: below `folder`, no part starting with '.', no ``*.log``."""
    if not folder.is_dir():
        return []
    out = []
    for path in folder.rglob("*"):
        rel = path.relative_to(folder).parts
        if path.is_file() and not any(part.startswith(".") for part in rel) and path.suffix != ".log":
            out.append(path)
    return sorted(out)


def checksum_folder(folder: Path) -> dict[str, list]:
    """``{relative path: [sha256, size]}`` of the files a commit records (empty when no folder)."""
    return {p.relative_to(folder).as_posix(): [sha256_file(p), p.stat().st_size] for p in _recorded_files(folder)}


def _sha256_stream(stream) -> str:
    digest = hashlib.sha256()
    while chunk := stream.read(_CHUNK):
        digest.update(chunk)
    return digest.hexdigest()


def recorded_checksums(fs: StoreFS, rel: str, read_rows: bool = False) -> dict[str, list]:
    """The checksums the result file `rel` records ({} for files written before they were recorded).

    FileNotFoundError when there is none; OSError / ``pyarrow.ArrowException`` when it cannot be
    read (its footer, or with ``read_rows`` every row group).
    """
    with fs.open_input_file(rel) as source:
        parquet = pq.ParquetFile(source)
        if read_rows:
            parquet.read()
        metadata = parquet.schema_arrow.metadata or {}
    return json.loads(metadata[ARTIFACTS_KEY]) if ARTIFACTS_KEY in metadata else {}


def _store_folder(layout: Layout, stage: str, key: str) -> str:
    """The artifact folder of a job in the store (relative to the root)."""
    return layout.rel(artifact_folder(layout, stage, key))


def check_job(layout: Layout, study: str, stage: str, key: str, full: bool = False) -> Damage | None:
    """None when the committed job looks intact in the store, else its :class:`Damage`.

    Always: the result file's footer reads and each recorded artifact exists with its size (one
    listing of the job's folder). ``full``: also every row group reads and every artifact's sha256
    matches (each artifact read once, from the store itself: on a URI root not the node's cache).
    """
    rel = layout.rel(layout.result_path(study, stage, key))
    try:
        recorded = recorded_checksums(layout.fs, rel, read_rows=full)
    except FileNotFoundError:
        return None   # not committed (or removed meanwhile): nothing to trust or distrust
    except (OSError, pa.ArrowException, ValueError) as exc:
        first = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        return Damage(study, stage, key, (f"unreadable result file {layout.display}/{rel}: {first}",))
    problems = _artifact_problems(layout, _store_folder(layout, stage, key), recorded, full)
    return Damage(study, stage, key, tuple(problems)) if problems else None


def _artifact_problems(layout: Layout, folder: str, recorded: dict[str, list], full: bool) -> list[str]:
    sizes = layout.fs.sizes(folder) if recorded else {}
    problems = []
    for rel, (sha, size) in sorted(recorded.items()):
        shown = f"{layout.display}/{folder}/{rel}"
        if rel not in sizes:
            problems.append(f"missing artifact {shown}")
        elif sizes[rel] != size:
            problems.append(f"artifact {shown}: {sizes[rel]} bytes, {size} recorded")
        elif full and _sha256_of(layout.fs, f"{folder}/{rel}") != sha:
            problems.append(f"artifact {shown}: sha256 differs from the recorded one")
    return problems


def _sha256_of(fs: StoreFS, rel: str) -> str | None:
    try:
        with fs.fs.open_input_stream(rel) as stream:
            return _sha256_stream(stream)
    except OSError:
        return None


def quarantine(layout: Layout, damaged: list[Damage]) -> str | None:
    """Move each damaged job's result file and artifact folder aside; returns the quarantine folder.

    ``<root>/quarantine/<UTC time>-<pid>/results/…`` and ``…/artifacts/<stage>/<key>/`` keep their
    paths relative to the root, on the root's own filesystem (a URI root's quarantine is in the
    bucket); ``reasons.json`` says why. The result file moves first: the job is then not committed.
    This node's cached copy of the artifacts is dropped. Returns the folder as :attr:`Layout.display` names it.
    """
    if not damaged:
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    target = f"quarantine/{stamp}-{os.getpid()}"
    moved: list[dict] = []
    for d in damaged:
        paths = []
        for source in (layout.rel(layout.result_path(d.study, d.stage, d.key)), _store_folder(layout, d.stage, d.key)):
            paths += [f"{layout.display}/{p}" for p in layout.fs.move_tree(source, f"{target}/{source}")]
        layout.forget_artifacts(d.stage, d.key)
        moved.append({"study": d.study, "stage": d.stage, "key": d.key, "problems": list(d.problems), "moved": paths})
    layout.fs.write_bytes(f"{target}/reasons.json", json.dumps(moved, indent=1).encode())
    return f"{layout.display}/{target}"


def has_artifacts(layout: Layout, stage: str, key: str) -> bool:
    """Whether the store holds an artifact folder for the job (its files, or resume points)."""
    return layout.fs.is_dir(_store_folder(layout, stage, key))


def remove_job(layout: Layout, study: str, stage: str, key: str) -> None:
    """Delete one job's artifacts (resume points first: a crash midway leaves it visibly damaged), then its result."""
    layout.forget_artifacts(stage, key)
    layout.fs.remove_tree(_store_folder(layout, stage, key))
    layout.fs.delete_file(layout.rel(layout.result_path(study, stage, key)), missing_ok=True)


def committed_sizes(layout, stage_of: dict[str, tuple[str, str]], sample: int = 20) -> dict[str, list[int]]:
    """Bytes (result file + recorded artifacts) of up to `sample` committed jobs per stage."""
    sizes: dict[str, list[int]] = {}
    for key, (study, stage) in stage_of.items():
        if len(sizes.get(stage, ())) >= sample:
            continue
        rel = layout.rel(layout.result_path(study, stage, key))
        try:
            artifacts = recorded_checksums(layout.fs, rel)
            if artifacts:
                sizes.setdefault(stage, []).append(layout.fs.info(rel).size + sum(s for _, s in artifacts.values()))
        except (OSError, pa.ArrowException, ValueError):
            continue
    return sizes


def saved_files(layout: Layout, keys: set[str], stage: str, name: str) -> dict[str, dict]:
    """``{key: parsed JSON}`` of the jobs of ``keys`` whose artifact folder holds ``name`` (unreadable: skipped)."""
    out = {}
    for key in sorted(keys):
        path = layout.artifacts_dir(stage, key, create=False) / name
        try:
            out[key] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
    return out
