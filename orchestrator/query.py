"""`asyncwm query`: the MLflow runs of a sweep as a table, CSV or JSON.

Built on :func:`store.tracking.search` (``mlflow.search_runs``). Cell fields and the stage are
run tags, so ``--filter rung=F`` becomes the filter string ``tags.`rung` = 'F'``. Every value is
checked before MLflow is touched, and a missing tracking database is an error rather than a
fresh empty one (a sqlite URI would otherwise create and migrate a new file).

    asyncwm query --study act3 --stage probe --filter rung=F --metric peak_separation --format csv
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, TextIO

import pandas as pd

from configs import PROFILES
from jobs.names import CELL_FIELDS, CELL_VALUES, INT_CELL_FIELDS, STAGES, STUDIES
from orchestrator.log import get
from orchestrator.selection import add_verbosity_args

_log = get("cmd.query")

DEFAULT_PROFILE = "local"
#: Studies a query may name (``all``, the default, means every ``asyncwm-*`` experiment).
QUERY_STUDIES: tuple[str, ...] = STUDIES
JOB_STAGES: tuple[str, ...] = STAGES
FILTER_FIELDS: tuple[str, ...] = (*CELL_FIELDS, "stage")
#: Prefixed filter names are passed through to MLflow as they are.
FILTER_PREFIXES: tuple[str, ...] = ("params.", "metrics.", "tags.")
STATUSES: tuple[str, ...] = ("FINISHED", "FAILED", "KILLED", "RUNNING", "any")
FORMATS: tuple[str, ...] = ("table", "csv", "json")


def offer(action: argparse.Action, values: Sequence[str]) -> argparse.Action:
    """Shell completion (argcomplete) of an option checked after parsing: it offers `values`."""
    action.completer = lambda **_: list(values)
    return action
INT_FIELDS = INT_CELL_FIELDS
BASE_COLUMNS: tuple[str, ...] = ("run_name", "key", "study", "stage", *CELL_FIELDS, "status")


class QueryError(ValueError):
    """Bad query input (exit status 2); the message names the allowed values."""

    status = 2


class NoDatabase(QueryError):
    """The root has no MLflow database: nothing has run there (exit status 1, as `status`,
    `report` and `verify` exit for a root with no store)."""

    status = 1


def cell_values() -> dict[str, tuple[str, ...]]:
    """Allowed values of the enumerated cell fields and of ``stage``."""
    return {**CELL_VALUES, "stage": JOB_STAGES}


def add_query_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``query`` subcommand to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p = subparsers.add_parser(
        "query",
        help="MLflow runs of a sweep as a table, CSV or JSON",
        description="List the MLflow runs of a profile's sweep (one run per job attempt), with their "
        "cell fields, status and chosen metrics. Cell fields and the stage are run tags.",
        epilog="example: asyncwm query --study act3 --stage probe --filter rung=F --metric peak_separation --format csv",
    )
    p.add_argument("--profile", default=DEFAULT_PROFILE,
                   help=f"one of {', '.join(PROFILES)} (default {DEFAULT_PROFILE}); picks the default root")
    p.add_argument("--root", default=None, help="store root (default ./asyncwm-runs/<profile>)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default sqlite:///<root>/mlflow.db; e.g. http://127.0.0.1:5000)")
    # the values are checked by cmd_query (exit 2 naming them), so argparse gets no `choices`: the same
    # values as every other command's --study show in the usage line and complete in the shell
    studies = (*QUERY_STUDIES, "all")
    offer(p.add_argument("--study", default="all", metavar="{" + ",".join(studies) + "}",
                         help="which study's runs (default all: every asyncwm-* experiment)"), studies)
    offer(p.add_argument("--stage", default=None, metavar="STAGE",
                         help=f"only runs of this stage: {', '.join(JOB_STAGES)}"), JOB_STAGES)
    p.add_argument("--filter", dest="filters", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help=f"keep runs whose tag KEY equals VALUE; KEY is one of {', '.join(FILTER_FIELDS)} "
                   f"(or prefixed {', '.join(p + 'NAME' for p in FILTER_PREFIXES)}); repeatable (--filter A=1 "
                   "--filter B=2; --filter A=1 B=2 too), all must hold")
    p.add_argument("--metric", dest="metrics", action="extend", nargs="+", default=[], metavar="M",
                   help="metric column(s) to show; M also selects the dotted variants M.* "
                   "(peak_separation -> peak_separation.cutoff, ...); 'all' shows every metric; default none")
    p.add_argument("--status", default="FINISHED",
                   help=f"run status, one of {', '.join(STATUSES)} (case-insensitive; default FINISHED)")
    offer(p.add_argument("--format", dest="fmt", default="table", metavar="{" + ",".join(FORMATS) + "}",
                         help="how the runs print on stdout (default table; the table hides cell columns that are "
                         "empty in every row, csv and json keep all columns); messages go to stderr"), FORMATS)
    p.add_argument("--json", dest="fmt", action="store_const", const="json", help="the same as --format json")
    add_verbosity_args(p, default=argparse.SUPPRESS)
    p.set_defaults(func=cmd_query)
    return p


# -- validation ------------------------------------------------------------------------------
def parse_filters(items: Iterable[str], stage: str | None = None) -> dict[str, str]:
    """``["rung=F", "seed=0"]`` -> ``{"rung": "F", "seed": "0"}``, validated (QueryError)."""
    allowed = f"{', '.join(FILTER_FIELDS)} or a name prefixed {', '.join(FILTER_PREFIXES)}"
    values = cell_values()
    out: dict[str, str] = {}
    pairs = [("stage", stage)] if stage is not None else []
    for item in items:
        name, sep, value = item.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise QueryError(f"malformed --filter {item!r}: expected KEY=VALUE with KEY one of {allowed}")
        pairs.append((name, value))
    for name, value in pairs:
        if name not in FILTER_FIELDS and not (name.startswith(FILTER_PREFIXES) and name.partition(".")[2]):
            raise QueryError(f"unknown filter field {name!r}; allowed: {allowed}")
        if name in values and value not in values[name]:
            raise QueryError(f"unknown {name} {value!r}; allowed: {', '.join(values[name])}")
        if name in INT_FIELDS and not value.isdigit():
            raise QueryError(f"{name} must be a non-negative integer, got {value!r}")
        if name.startswith("metrics."):
            try:
                float(value)
            except ValueError:
                raise QueryError(f"{name} filter needs a number, got {value!r}") from None
        if name in out and out[name] != value:
            raise QueryError(f"conflicting filters {name}={out[name]!r} and {name}={value!r}")
        out[name] = value
    return out


def _choice(kind: str, value: str, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise QueryError(f"unknown {kind} {value!r}; allowed: {', '.join(allowed)}")
    return value


def tracking_uri_of(args: argparse.Namespace) -> str:
    """``--tracking-uri``, else ``sqlite:///<root>/mlflow.db`` with the CLI's default root.

    A URI carrying credentials (either option) is a QueryError whose message holds no URI.
    """
    from store.redact import CredentialError, check_uri, is_uri

    try:
        if args.tracking_uri:
            return check_uri(args.tracking_uri, "--tracking-uri")
        if args.root and is_uri(args.root) and not args.root.startswith("file://"):
            check_uri(args.root, "--root")
            raise QueryError("a filesystem URI --root has no local MLflow database: pass --tracking-uri")
    except CredentialError as exc:
        raise QueryError(str(exc)) from None
    from store.layout import Layout
    from store.manifest import with_recorded_server

    # the server the root's runs logged to, else its own file (a path or file:// URI)
    return with_recorded_server(Layout(args.root or os.path.join("asyncwm-runs", args.profile))).mlflow_uri


def check_database(tracking_uri: str) -> None:
    """A sqlite URI must name an existing file: never create (and migrate) an empty DB here."""
    if not tracking_uri.startswith("sqlite:"):
        return
    from store._mlflow import sqlite_path

    db = sqlite_path(tracking_uri)
    if db is not None and not db.is_file():
        raise NoDatabase(f"no MLflow database at {db}: run `asyncwm run` for this profile first, "
                         "or point --root / --tracking-uri at an existing store")


# -- the query -------------------------------------------------------------------------------
def query_runs(
    tracking_uri: str,
    study: str | None = None,
    filters: Mapping[str, str] | None = None,
    metrics: Sequence[str] = (),
    status: str | None = "FINISHED",
) -> pd.DataFrame:
    """Runs as a DataFrame with :data:`BASE_COLUMNS` then one column per selected metric.

    ``metrics``: names without the ``metrics.`` prefix; a name also selects its dotted
    variants (``M.*``), ``"all"`` every metric; a metric no run has is a column of NaN.
    ``status`` None means any status. Rows are sorted by study, stage and cell (seeds
    numerically), then start time.
    """
    from store.tracking import search

    df = search(tracking_uri, study=study, filters=dict(filters or {}), metrics=None, status=status)
    present = sorted(c[len("metrics."):] for c in df.columns if c.startswith("metrics."))
    chosen: list[str] = []
    for m in metrics:
        picks = present if m == "all" else [n for n in present if n == m or n.startswith(m + ".")] or [m]
        chosen += [n for n in picks if n not in chosen]
    out = pd.DataFrame({c: _column(df, "asyncwm.key" if c == "key" else c) for c in BASE_COLUMNS})
    for m in chosen:
        out[m] = pd.to_numeric(df[f"metrics.{m}"], errors="coerce") if f"metrics.{m}" in df.columns else math.nan
    out.attrs["metrics_present"] = present
    if out.empty:
        return out
    rows, started = out.to_dict(orient="records"), list(df["start_time"])
    order = sorted(range(len(out)), key=lambda i: _sort_key(rows[i], started[i]))
    return out.iloc[order].reset_index(drop=True)


def _column(df: pd.DataFrame, name: str) -> pd.Series:
    if name not in df.columns:
        return pd.Series([None] * len(df), index=df.index, dtype=object)
    return df[name].astype(object).where(df[name].notna(), None)


def _sort_key(row: Mapping[str, Any], started: Any) -> tuple:
    parts: list[tuple[int, Any]] = []
    for c in ("study", "stage", *CELL_FIELDS):
        v = row[c]
        if v is None:
            parts.append((0, ""))
        elif c in INT_FIELDS and str(v).isdigit():
            parts.append((1, int(v)))
        else:
            parts.append((2, str(v)))
    return (*parts, str(started))


# -- output ----------------------------------------------------------------------------------
def to_records(df: pd.DataFrame) -> list[dict[str, Any]]:
    """JSON-ready rows: integer seeds as ints, missing values and NaN as None."""
    records: list[dict[str, Any]] = []
    for row in df.to_dict(orient="records"):
        rec: dict[str, Any] = {}
        for k, v in row.items():
            if v is None or (isinstance(v, float) and math.isnan(v)):
                rec[k] = None
            elif k in INT_FIELDS and str(v).isdigit():
                rec[k] = int(v)
            elif isinstance(v, float):
                rec[k] = float(v)
            else:
                rec[k] = v
        records.append(rec)
    return records


def write_output(df: pd.DataFrame, fmt: str, out: TextIO) -> None:
    if fmt == "csv":
        df.to_csv(out, index=False, lineterminator="\n")
    elif fmt == "json":
        json.dump(to_records(df), out, indent=1)
        out.write("\n")
    else:
        keep = [c for c in df.columns if c not in CELL_FIELDS or df[c].notna().any()]
        text = df[keep].to_string(index=False, na_rep="", float_format=lambda x: f"{x:.6g}")
        out.write(text + "\n")


def cmd_query(args: argparse.Namespace) -> int:
    """Run ``asyncwm query`` for parsed ``args``; 0 on success, 2 on bad input, 1 for a missing DB
    or one that cannot be read."""
    try:
        _choice("profile", args.profile, PROFILES)
        _choice("study", args.study, (*QUERY_STUDIES, "all"))
        fmt = _choice("format", args.fmt, FORMATS)
        status = "any" if args.status.lower() == "any" else _choice("status", args.status.upper(), STATUSES)
        filters = parse_filters(args.filters, args.stage)
        tracking_uri = tracking_uri_of(args)
        check_database(tracking_uri)
    except QueryError as exc:
        _log.error(str(exc))
        return exc.status
    from store.endpoints import tracking_server_down
    from store.redact import display_uri, redact
    from store.tracking import TRACKING_ERRORS

    if why := tracking_server_down(tracking_uri):   # a dead server: MLflow's retries take minutes
        _log.error(f"no MLflow server answers at {display_uri(tracking_uri)} ({why}); start it, "
                   "or pass --tracking-uri")
        return 1
    try:
        df = query_runs(tracking_uri, None if args.study == "all" else args.study, filters, args.metrics,
                        None if status == "any" else status)
    except (*TRACKING_ERRORS, OSError, ValueError) as exc:
        _log.error(f"cannot query {display_uri(tracking_uri)}: {redact(str(exc))}")
        return 1
    if not df.empty:
        blank = [m for m in df.columns[len(BASE_COLUMNS):] if df[m].isna().all()]
        present = df.attrs.get("metrics_present", [])
        if absent := [m for m in blank if m not in present]:
            # a misspelt name looks like missing data: say which columns no selected run has
            _log.warning(f"no selected run has metric {', '.join(absent)}; "
                         f"metrics of these runs: {', '.join(present) or 'none'}")
        if nan := [m for m in blank if m in present]:
            _log.info(f"note: no selected run has a value for metric {', '.join(nan)}: where logged, it "
                      "is NaN (an undefined value, e.g. a score with nothing to score)")
    if df.empty and fmt == "table":
        _log.info("no runs match")
        return 0
    write_output(df, fmt, sys.stdout)
    return 0
