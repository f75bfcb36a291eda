"""Damage detection for committed jobs: artifact checksums, checks, and the quarantine.

A commit records ``{relative path: [sha256, size]}`` of the files in the job's artifact folder
(:func:`checksum_folder`; names starting with '.' and ``*.log`` files are not recorded) in its
result file's schema metadata (:data:`store.results.ARTIFACTS_KEY`). :func:`check_job` lists
what is wrong with one committed job: a result file that cannot be read, a recorded artifact
that is missing or has another size (cheap: a footer read and a stat per file) and, with
``full=True``, another sha256 or a row group that cannot be read. :func:`quarantine` moves a
damaged job's result file and artifact folder to ``<root>/quarantine/<UTC time>-<pid>/`` under
the same relative paths, with ``reasons.json``; nothing is ever deleted. Results committed
before checksums were recorded are checked for readability only. On a URI root (see
:mod:`store.remote`) the checks find nothing: reading every footer remotely is not cheap.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from store.atomic import atomic_write_json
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
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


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


def recorded_checksums(path: Path, read_rows: bool = False) -> dict[str, list]:
    """The checksums a result file records ({} for files written before they were recorded).

    Raises OSError / ``pyarrow.ArrowException`` when the file cannot be read (its footer, or
    with ``read_rows`` every row group).
    """
    parquet = pq.ParquetFile(path)
    if read_rows:
        parquet.read()
    metadata = parquet.schema_arrow.metadata or {}
    return json.loads(metadata[ARTIFACTS_KEY]) if ARTIFACTS_KEY in metadata else {}


def check_job(layout: Layout, study: str, stage: str, key: str, full: bool = False) -> Damage | None:
    """None when the committed job looks intact, else its :class:`Damage`.

    Always: the result file's footer reads and each recorded artifact exists with its size.
    ``full``: also every row group reads and every artifact's sha256 matches.
    """
    if layout.remote is not None:
        return None
    path = layout.result_path(study, stage, key)
    try:
        recorded = recorded_checksums(path, read_rows=full)
    except FileNotFoundError:
        return None   # not committed (or removed meanwhile): nothing to trust or distrust
    except (OSError, pa.ArrowException, ValueError) as exc:
        first = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        return Damage(study, stage, key, (f"unreadable result file {path}: {first}",))
    folder = artifact_folder(layout, stage, key)
    problems = []
    for rel, (sha, size) in sorted(recorded.items()):
        file = folder / rel
        try:
            actual = file.stat().st_size
        except FileNotFoundError:
            problems.append(f"missing artifact {file}")
            continue
        if actual != size:
            problems.append(f"artifact {file}: {actual} bytes, {size} recorded")
        elif full and sha256_file(file) != sha:
            problems.append(f"artifact {file}: sha256 differs from the recorded one")
    return Damage(study, stage, key, tuple(problems)) if problems else None


def quarantine(layout: Layout, damaged: list[Damage]) -> Path | None:
    """Move each damaged job's result file and artifact folder aside; returns the quarantine folder.

    ``<root>/quarantine/<UTC time>-<pid>/results/…`` and ``…/artifacts/<stage>/<key>/`` keep
    their paths relative to the root; ``reasons.json`` says why. The job is then not committed.
    """
    if not damaged:
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    target = layout.root / "quarantine" / f"{stamp}-{os.getpid()}"
    moved: list[dict] = []
    for d in damaged:
        paths = []
        for source in (layout.result_path(d.study, d.stage, d.key), artifact_folder(layout, d.stage, d.key)):
            if source.exists():
                dest = target / source.relative_to(layout.root)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(source, dest)   # same file system: a rename, never a copy
                paths.append(str(dest))
        moved.append({"study": d.study, "stage": d.stage, "key": d.key, "problems": list(d.problems), "moved": paths})
    atomic_write_json(target / "reasons.json", moved, indent=1)
    return target


def remove_job(layout: Layout, study: str, stage: str, key: str) -> None:
    """Delete one job's artifacts (resume points first: a crash midway leaves it visibly damaged), then its result."""
    folder = artifact_folder(layout, stage, key)
    if folder.exists():
        shutil.rmtree(folder)
    result = layout.result_path(study, stage, key)
    if layout.remote is not None:
        prefix = layout.rel(folder)
        for rel in layout.remote.list_files(prefix, recursive=True):
            layout.remote.delete(f"{prefix}/{rel}")
        with contextlib.suppress(FileNotFoundError):
            layout.remote.delete(layout.rel(result))
        return
    result.unlink(missing_ok=True)


def committed_sizes(layout, stage_of: dict[str, tuple[str, str]], sample: int = 20) -> dict[str, list[int]]:
    """Bytes (result file + recorded artifacts) of up to `sample` committed jobs per stage."""
    sizes: dict[str, list[int]] = {}
    for key, (study, stage) in stage_of.items():
        if len(sizes.get(stage, ())) >= sample:
            continue
        path = layout.result_path(study, stage, key)
        try:
            meta = pq.read_schema(path).metadata or {}
            if ARTIFACTS_KEY in meta:
                artifacts = json.loads(meta[ARTIFACTS_KEY])
                sizes.setdefault(stage, []).append(path.stat().st_size + sum(s for _, s in artifacts.values()))
        except (OSError, ValueError):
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
