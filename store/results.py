"""The result dataset: one Parquet file per job, the single truth of "done".

Layout (hive-partitioned, long format, one row per value)::

    <root>/results/study=<study>/stage=<stage>/<key>.parquet

A job commits by writing its file atomically through the root's filesystem (:mod:`store.fs`: a
hidden temp name moved into place, on a local folder and an object store alike); a job with zero rows still
writes a zero-row file, so "committed" is exactly "the file exists" (:mod:`store.integrity`
checks that it is also intact). The file's schema metadata :data:`ARTIFACTS_KEY` records the
sha256 and size of the job's artifact files, so the record commits in the same rename. Parquet
cannot be appended to, hence one file per job. Readers use :mod:`pyarrow.dataset` with the
explicit :data:`RESULT_SCHEMA`, ignore names starting with ``.`` or ``_`` (temp files), and skip
an unreadable file with a :class:`DamagedResultWarning` instead of failing as a whole.
"""

from __future__ import annotations

import json
import re
import time
import warnings
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from store.layout import Layout

_REQUIRED = ("key", "study", "stage", "metric", "value")
#: Schema metadata key of a result file: JSON ``{relative path: [sha256, size]}`` of its job's artifacts.
ARTIFACTS_KEY = b"asyncwm.artifacts"


class DamagedResultWarning(UserWarning):
    """A committed result file could not be read and was left out of a read."""

_TS = pa.timestamp("us", tz="UTC")

#: Cell fields: which grid cell a row belongs to (unused ones are null).
CELL_COLUMNS: tuple[str, ...] = (
    "env", "world", "schedule", "rung", "seed", "eval_seed", "arm", "protocol", "tier", "horizon",
)  # fmt: skip
#: Provenance, added to every row by :func:`write_result` (older files lack the last five: read as null).
#: Training stages only: `step_s` (mean optimizer step), `steps_wall_s` (wall inside them), committing attempt.
PROVENANCE_COLUMNS: tuple[str, ...] = (
    "profile", "config_hash", "code_version", "started_at", "finished_at", "wall_s", "host",
    "device", "precision", "hardware", "step_s", "steps_wall_s",
)  # fmt: skip

RESULT_SCHEMA: pa.Schema = pa.schema(
    [
        pa.field("key", pa.string(), nullable=False),
        pa.field("study", pa.string(), nullable=False),
        pa.field("stage", pa.string(), nullable=False),
        pa.field("env", pa.string()),
        pa.field("world", pa.string()),
        pa.field("schedule", pa.string()),
        pa.field("rung", pa.string()),
        pa.field("seed", pa.int64()),
        pa.field("eval_seed", pa.int64()),
        pa.field("arm", pa.string()),
        pa.field("protocol", pa.string()),
        pa.field("tier", pa.string()),
        pa.field("horizon", pa.int64()),
        pa.field("metric", pa.string(), nullable=False),
        pa.field("value", pa.float64(), nullable=False),
        pa.field("profile", pa.string()),
        pa.field("config_hash", pa.string()),
        pa.field("code_version", pa.string()),
        pa.field("started_at", _TS),
        pa.field("finished_at", _TS),
        pa.field("wall_s", pa.float64()),
        pa.field("host", pa.string()),
        # where it computed: device kind ("cpu"/"cuda"), computing precision, CPU or GPU model (with CUDA and
        # driver); null in result files written before they were recorded
        pa.field("device", pa.string()),
        pa.field("precision", pa.string()),
        pa.field("hardware", pa.string()),
        pa.field("step_s", pa.float64()),
        pa.field("steps_wall_s", pa.float64()),
    ]
)
COLUMNS: tuple[str, ...] = tuple(RESULT_SCHEMA.names)

_PARTITIONING = ds.partitioning(pa.schema([("study", pa.string()), ("stage", pa.string())]), flavor="hive")
# Names that become path segments: no separators, no '=', never hidden.
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
_INT_COLUMNS = frozenset(f.name for f in RESULT_SCHEMA if pa.types.is_integer(f.type))
_TS_COLUMNS = frozenset(f.name for f in RESULT_SCHEMA if pa.types.is_timestamp(f.type))


def check_name(kind: str, value: str) -> str:
    """Validate a key, study or stage used in a path; returns it or raises ValueError."""
    if not isinstance(value, str) or not _NAME_RE.match(value) or value.endswith(".parquet"):
        raise ValueError(f"invalid {kind} {value!r}: use letters, digits and '_.+-', not starting with '.', '_' or '-'")
    return value


def _to_utc(column: str, value: Any) -> datetime | None:
    """Accept datetime (naive = UTC), ISO-8601 string, or POSIX seconds."""
    if value is None:
        return None
    if isinstance(value, pd.Timestamp):
        value = value.to_pydatetime()
    if isinstance(value, datetime):
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)
    if isinstance(value, str):
        return _to_utc(column, datetime.fromisoformat(value))
    if isinstance(value, int | float) and not isinstance(value, bool):
        return datetime.fromtimestamp(float(value), tz=UTC)
    raise ValueError(f"column {column!r}: cannot read {value!r} as a timestamp")


def _check_columns(where: str, names: Iterable[str], allowed: Iterable[str]) -> None:
    unknown = sorted(set(names) - set(allowed))
    if unknown:
        raise ValueError(f"{where}: unknown column(s) {unknown}; allowed: {sorted(allowed)}")


def build_table(
    study: str, stage: str, key: str, rows: list[Mapping[str, Any]], provenance: Mapping[str, Any]
) -> pa.Table:
    """Validate rows + provenance and build a table with exactly :data:`RESULT_SCHEMA`."""
    _check_columns("provenance", provenance, PROVENANCE_COLUMNS)
    fixed = {"key": key, "study": study, "stage": stage}
    records: list[dict[str, Any]] = []
    for i, row in enumerate(rows):
        _check_columns(f"row {i}", row, COLUMNS)
        record: dict[str, Any] = dict.fromkeys(COLUMNS)
        record.update(row)
        for name, given in {**fixed, **provenance}.items():
            if row.get(name) is not None and row[name] != given:
                raise ValueError(f"row {i}: {name}={row[name]!r} conflicts with {given!r}")
            record[name] = given
        for name in _REQUIRED:
            if record[name] is None:
                raise ValueError(f"row {i}: column {name!r} must not be null")
        value = record["value"]
        if isinstance(value, bool | str) or not hasattr(value, "__float__"):
            raise ValueError(f"row {i}: value must be a number, got {value!r}")
        record["value"] = float(value)
        for name in _INT_COLUMNS:
            v = record[name]
            if v is not None:
                if isinstance(v, bool) or (isinstance(v, float) and not v.is_integer()):
                    raise ValueError(f"row {i}: column {name!r} must be an integer, got {v!r}")
                record[name] = int(v)
        for name in _TS_COLUMNS:
            record[name] = _to_utc(name, record[name])
        for name in ("wall_s", "step_s", "steps_wall_s"):
            if record[name] is not None:
                record[name] = float(record[name])
        records.append(record)
    if not records:
        return RESULT_SCHEMA.empty_table()
    return pa.Table.from_pylist(records, schema=RESULT_SCHEMA)


def write_result(
    layout: Layout,
    study: str,
    stage: str,
    key: str,
    rows: list[Mapping[str, Any]],
    provenance: Mapping[str, Any] | None = None,
    artifacts: Mapping[str, list] | None = None,
) -> Path:
    """Commit one job: write ``results/study=<study>/stage=<stage>/<key>.parquet`` atomically.

    ``rows`` carry any subset of :data:`COLUMNS` (missing ones are null; ``key``, ``study``
    and ``stage`` are filled in); ``provenance`` (a subset of :data:`PROVENANCE_COLUMNS`) is
    added to every row. Unknown columns, null required columns (``metric``, ``value``) and
    bad names raise ``ValueError`` before anything is written. Zero rows still write a
    (zero-row) file. Re-writing a key replaces the file atomically. ``artifacts`` (from
    :func:`store.integrity.checksum_folder`) is stored under :data:`ARTIFACTS_KEY`. Returns the path.
    """
    check_name("study", study)
    check_name("stage", stage)
    check_name("key", key)
    table = build_table(study, stage, key, rows, provenance or {})
    if artifacts is not None:
        table = table.replace_schema_metadata({ARTIFACTS_KEY: json.dumps(dict(artifacts), sort_keys=True)})
    path = layout.result_path(study, stage, key)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    layout.fs.write_bytes(layout.rel(path), sink.getvalue().to_pybytes())   # temp name, then moved into place
    return path


def _partition(name: str, field: str) -> str | None:
    """``study=act3`` -> ``act3`` (None for any other name)."""
    return name[len(field) + 1:] if name.startswith(f"{field}=") else None


def _iter_result_files(layout: Layout, study: str | None = None, stage: str | None = None):
    """Yield ``(study, stage, key)`` of committed files, by listing names only (one listing per folder)."""
    fs = layout.fs
    for sd in fs.children("results"):
        s = _partition(sd.base_name, "study")
        if s is None or sd.type != pafs.FileType.Directory or study not in (None, s):
            continue
        for gd in fs.children(sd.path):
            g = _partition(gd.base_name, "stage")
            if g is None or gd.type != pafs.FileType.Directory or stage not in (None, g):
                continue
            for name in fs.list_files(gd.path):
                if name.endswith(".parquet") and not name.startswith((".", "_")):
                    yield s, g, name[: -len(".parquet")]


def committed_keys(layout: Layout, study: str | None = None, stage: str | None = None) -> set[str]:
    """Keys of committed jobs (file names only, no Parquet reads)."""
    return {key for _, _, key in _iter_result_files(layout, study, stage)}


def committed_index(layout: Layout) -> dict[str, tuple[str, str]]:
    """Committed ``key -> (study, stage)``, by listing names only."""
    return {key: (s, g) for s, g, key in _iter_result_files(layout)}


def is_committed(layout: Layout, study: str, stage: str, key: str) -> bool:
    """Whether one job's result file exists."""
    return layout.fs.is_file(layout.rel(layout.result_path(study, stage, key)))


def _filter_expression(filters: Mapping[str, Any] | ds.Expression | None) -> ds.Expression | None:
    """``{col: value}`` (equality; a list/tuple/set means "is in"; None means "is null")."""
    if filters is None or isinstance(filters, ds.Expression):
        return filters
    _check_columns("filters", filters, COLUMNS)
    expr: ds.Expression | None = None
    for name, want in filters.items():
        field = ds.field(name)
        if want is None:
            term = field.is_null()
        elif isinstance(want, list | tuple | set | frozenset):
            term = field.isin(list(want))
        else:
            term = field == want
        expr = term if expr is None else expr & term
    return expr


def _types_mapper(dtype: pa.DataType) -> Any:
    return pd.Int64Dtype() if pa.types.is_integer(dtype) else None   # integer cell fields stay so with nulls


def read_table(
    layout: Layout,
    study: str | None = None,
    stage: str | None = None,
    filters: Mapping[str, Any] | ds.Expression | None = None,
    columns: list[str] | None = None,
) -> pa.Table:
    """Read committed results as an Arrow table with :data:`RESULT_SCHEMA`.

    Safe while other processes commit: temp files are hidden ('.' prefix), committed files
    are complete (atomic rename), and a file that vanishes between listing and reading (a
    concurrent replace/delete) makes the read retry.
    """
    root = layout.results_dir
    if study is not None:
        check_name("study", study)
        root = root / f"study={study}"
        if stage is not None:
            check_name("stage", stage)
            root = root / f"stage={stage}"
    expr = _filter_expression(filters)
    if study is not None:
        extra = ds.field("study") == study
        if stage is not None:
            extra = extra & (ds.field("stage") == stage)
        expr = extra if expr is None else expr & extra
    elif stage is not None:
        check_name("stage", stage)
        extra = ds.field("stage") == stage
        expr = extra if expr is None else expr & extra
    if columns is not None:
        _check_columns("columns", columns, COLUMNS)
    empty = RESULT_SCHEMA.empty_table()
    if columns is not None:
        empty = empty.select(columns)
    fs, source = layout.fs.fs, layout.rel(root)
    if not layout.fs.is_dir(source):
        return empty
    for attempt in range(5):
        try:
            dataset = ds.dataset(
                source,
                filesystem=fs,
                format="parquet",
                schema=RESULT_SCHEMA,
                # Partition fields come from the path; below results/ only the fixed part.
                partitioning=_PARTITIONING if study is None else None,
                ignore_prefixes=[".", "_"],
            )
        except (FileNotFoundError, OSError) as exc:
            # Listing raced a replace or delete: retry.
            if attempt == 4 or not _looks_like_vanished(exc):
                raise
            time.sleep(0.01 * 2**attempt)
            continue
        try:
            return dataset.to_table(columns=columns, filter=expr)
        except (OSError, pa.ArrowException):
            # A listed file vanished (a concurrent replace or delete): retry; else one is damaged: skip it.
            if attempt == 4 or not _any_vanished(dataset.files, fs):
                return _read_readable(dataset.files, fs, columns, expr, empty)
            time.sleep(0.01 * 2**attempt)
    return empty  # pragma: no cover


def _read_readable(files: list[str], fs, columns: list[str] | None, expr: ds.Expression | None,
                   empty: pa.Table) -> pa.Table:
    """Read file by file (every column is stored in each file), warning about and skipping the unreadable."""
    tables = []
    for path in files:
        try:
            one = ds.dataset(path, filesystem=fs, format="parquet", schema=RESULT_SCHEMA)
            tables.append(one.to_table(columns=columns, filter=expr))
        except FileNotFoundError:
            continue   # replaced or removed since the listing
        except (OSError, pa.ArrowException) as exc:
            warnings.warn(f"skipping damaged result file {path}: {str(exc).splitlines()[0][:200]}",
                          DamagedResultWarning, stacklevel=3)
    return pa.concat_tables(tables) if tables else empty


def _any_vanished(files: list[str], fs) -> bool:
    return any(info.type == pafs.FileType.NotFound for info in fs.get_file_info(files))


def _looks_like_vanished(exc: BaseException) -> bool:
    return isinstance(exc, FileNotFoundError) or "No such file" in str(exc) or "not found" in str(exc)


def read_results(
    layout: Layout,
    study: str | None = None,
    stage: str | None = None,
    filters: Mapping[str, Any] | ds.Expression | None = None,
    columns: list[str] | None = None,
) -> pd.DataFrame:
    """Committed results as a DataFrame (all :data:`COLUMNS` unless ``columns``).

    ``filters`` is ``{column: value}`` (a list means "is in", None "is null") or a
    ``pyarrow.dataset`` expression. Integer columns use pandas' nullable ``Int64``;
    timestamps are tz-aware UTC.
    """
    table = read_table(layout, study, stage, filters, columns)
    return table.to_pandas(types_mapper=_types_mapper)
