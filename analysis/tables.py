"""Paired rung-contrast tables over the long-format results frame (SPEC §9, DESIGN §3).

Input: a long DataFrame with (at least) the columns ``group_cols + ["rung", pair_col, "value"]``,
already filtered to ONE metric, one value per (group, rung, pair). Output: one row per group::

    group_cols... | <rung>... | <extra>... | delta | half_width | n

* ``<rung>`` = mean over the pairs available for that rung (NaN if none).
* ``delta`` = mean of ``contrast[0] - contrast[1]`` over COMPLETE pairs only (both rungs
  present), ``half_width`` from :func:`analysis.stats.paired_t_interval`, ``n`` = number of
  complete pairs (0 → delta and half_width NaN; 1 → half_width NaN).
* Every expected (group, rung, pair) cell absent from the data is returned in ``missing``
  (columns ``group_cols + ["rung", pair_col]``): nothing is silently dropped. A NaN ``value``
  counts as absent.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from analysis.stats import paired_t_interval

RUNGS: tuple[str, ...] = ("A-ZOH", "F-blind", "F")
CONTRAST: tuple[str, str] = ("F", "F-blind")
POOLED = "pooled"

#: Display order of the SPEC's names; values not listed sort after these (numbers, then text).
DEFAULT_ORDERS: dict[str, tuple[str, ...]] = {
    "study": ("act1", "act2", "act3", "finetune"),
    "protocol": ("cutoff", "sensor_faithful"),
    "env": ("Ant-v4", "HalfCheetah-v4", "Walker2d-v4"),
    "world": ("reveal", "causal"),
    "schedule": ("periodic", "jitter10", "jitter50"),
    "rung": RUNGS,
    "tier": ("fast", "medium", "slow"),
    "arm": ("aligned", "teacher_forced"),
}

ExtraCol = Callable[[pd.DataFrame], Any] | Any
Key = tuple[Hashable, ...]


def norm_value(v: Any) -> Hashable:
    """Canonical hashable form of a cell value: nulls → None, integral floats → int, numpy → py."""
    if isinstance(v, tuple):
        return tuple(norm_value(x) for x in v)
    if v is None or v is pd.NA or v is pd.NaT:
        return None
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return None
        return int(f) if f.is_integer() else f
    if isinstance(v, np.str_):
        return str(v)
    return v


def _rank(col: str, v: Hashable, orders: Mapping[str, Sequence[Any]]) -> tuple:
    if v is None:
        return (4, 0, 0.0, "")
    if v == POOLED:
        return (3, 0, 0.0, "")
    order = orders.get(col, ())
    if v in order:
        return (0, list(order).index(v), 0.0, "")
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (1, 0, float(v), "")
    return (2, 0, 0.0, str(v))


def sort_key(cols: Sequence[str], orders: Mapping[str, Sequence[Any]] | None = None
             ) -> Callable[[Key], tuple]:
    """Key function for tuples of values of ``cols``: SPEC order, numbers, text, "pooled", null."""
    merged = {**DEFAULT_ORDERS, **(orders or {})}
    return lambda key: tuple(_rank(c, v, merged) for c, v in zip(cols, key, strict=True))


def row_keys(df: pd.DataFrame, cols: Sequence[str]) -> list[Key]:
    """Row-wise normalized key tuples, shape (len(df),)."""
    if not cols:
        return [()] * len(df)
    columns = [df[c].tolist() for c in cols]
    return [tuple(norm_value(v) for v in row) for row in zip(*columns, strict=True)]


def _check_input(df: pd.DataFrame, group_cols: Sequence[str], pair_col: str,
                 rungs: Sequence[str], contrast: Sequence[str]) -> None:
    need = [*group_cols, "rung", pair_col, "value"]
    absent = [c for c in need if c not in df.columns]
    if absent:
        raise ValueError(f"results frame lacks columns {absent}")
    if len(contrast) != 2 or any(r not in rungs for r in contrast):
        raise ValueError(f"contrast {tuple(contrast)} must be two of rungs {tuple(rungs)}")
    if "metric" in df.columns:
        metrics = sorted({str(m) for m in df["metric"].dropna().unique()})
        if len(metrics) > 1:
            raise ValueError(f"results frame must hold one metric, got {metrics}")


def _collect(df: pd.DataFrame, group_cols: Sequence[str], pair_col: str, rungs: Sequence[str]
             ) -> tuple[dict[Key, dict[str, dict[Hashable, float]]], dict[Key, list[int]]]:
    """data[group][rung][pair] = value (NaN values skipped) and row positions per group.

    Raises ValueError on duplicate (group, rung, pair) rows (a store bug).
    """
    groups = row_keys(df, group_cols)
    rung_vals = [norm_value(r) for r in df["rung"].tolist()]
    pairs = [norm_value(p) for p in df[pair_col].tolist()]
    values = df["value"].to_numpy(dtype=float)
    data: dict[Key, dict[str, dict[Hashable, float]]] = {}
    positions: dict[Key, list[int]] = {}
    seen: set[tuple] = set()
    dups: list[tuple] = []
    for i, (g, r, p, v) in enumerate(zip(groups, rung_vals, pairs, values, strict=True)):
        if r not in rungs:
            continue
        cell = (g, r, p)
        if cell in seen:
            dups.append(cell)
            continue
        seen.add(cell)
        positions.setdefault(g, []).append(i)
        per_rung = data.setdefault(g, {})
        if not math.isnan(v):
            per_rung.setdefault(r, {})[p] = float(v)
    if dups:
        shown = "; ".join(f"{dict(zip(group_cols, g, strict=True))} rung={r} {pair_col}={p}"
                          for g, r, p in dups[:5])
        raise ValueError(f"{len(dups)} duplicate (group, rung, {pair_col}) values — "
                         f"store bug? e.g. {shown}")
    return data, positions


def _expected_cells(expected: pd.DataFrame | None, data: Mapping[Key, Mapping[str, Mapping]],
                    positions: Mapping[Key, list[int]], df: pd.DataFrame, group_cols: Sequence[str],
                    pair_col: str, rungs: Sequence[str]) -> set[tuple]:
    """Expected (group, rung, pair) cells: from ``expected`` or, if None, inferred per group as
    (pairs seen for any rung) × rungs."""
    if expected is not None:
        need = [*group_cols, "rung", pair_col]
        absent = [c for c in need if c not in expected.columns]
        if absent:
            raise ValueError(f"expected frame lacks columns {absent}")
        gk = row_keys(expected, group_cols)
        rk = [norm_value(r) for r in expected["rung"].tolist()]
        pk = [norm_value(p) for p in expected[pair_col].tolist()]
        return {(g, r, p) for g, r, p in zip(gk, rk, pk, strict=True) if r in rungs}
    cells: set[tuple] = set()
    pairs_all = [norm_value(p) for p in df[pair_col].tolist()]
    for g, pos in positions.items():
        for p in {pairs_all[i] for i in pos}:
            cells.update((g, r, p) for r in rungs)
    return cells


def _group_row(g: Key, per_rung: Mapping[str, Mapping[Hashable, float]], sub: pd.DataFrame,
               group_cols: Sequence[str], rungs: Sequence[str], contrast: Sequence[str],
               extra_cols: Mapping[str, ExtraCol] | None, pair_order: Callable) -> dict[str, Any]:
    row: dict[str, Any] = dict(zip(group_cols, g, strict=True))
    for r in rungs:
        vals = list(per_rung.get(r, {}).values())
        row[r] = float(np.mean(vals)) if vals else math.nan
    for name, spec in (extra_cols or {}).items():
        row[name] = spec(sub) if callable(spec) else spec
    hi, lo = per_rung.get(contrast[0], {}), per_rung.get(contrast[1], {})
    complete = sorted(set(hi) & set(lo), key=pair_order)
    if complete:
        pi = paired_t_interval([hi[p] for p in complete], [lo[p] for p in complete])
        row["delta"], row["half_width"] = pi.mean, pi.half_width
    else:
        row["delta"], row["half_width"] = math.nan, math.nan
    row["n"] = len(complete)
    return row


def _build(df: pd.DataFrame, group_cols: Sequence[str], pair_col: str, rungs: Sequence[str],
           contrast: Sequence[str], expected: pd.DataFrame | None,
           extra_cols: Mapping[str, ExtraCol] | None, sort_orders: Mapping[str, Sequence] | None
           ) -> tuple[list[dict[str, Any]], list[tuple]]:
    _check_input(df, group_cols, pair_col, rungs, contrast)
    df = df.reset_index(drop=True)
    data, positions = _collect(df, group_cols, pair_col, rungs)
    cells = _expected_cells(expected, data, positions, df, group_cols, pair_col, rungs)
    present = {(g, r, p) for g, pr in data.items() for r, pv in pr.items() for p in pv}
    missing = cells - present
    groups = set(data) | {g for g, _, _ in cells}
    gkey = sort_key(group_cols, sort_orders)
    pkey = sort_key([pair_col], sort_orders)
    rows = [
        _group_row(g, data.get(g, {}), df.iloc[positions.get(g, [])], group_cols, rungs,
                   contrast, extra_cols, lambda p: pkey((p,)))
        for g in sorted(groups, key=gkey)
    ]
    mkey = sort_key([*group_cols, "rung", pair_col], sort_orders)
    miss = sorted(((*g, r, p) for g, r, p in missing), key=mkey)
    return rows, miss


def _frame(rows: list[dict[str, Any]], columns: list[str]) -> pd.DataFrame:
    out = pd.DataFrame(rows, columns=columns)
    out["n"] = out["n"].astype("int64")
    return out


def rung_contrast_table(
    df: pd.DataFrame,
    group_cols: list[str],
    pair_col: str,
    rungs: Sequence[str] = RUNGS,
    contrast: Sequence[str] = CONTRAST,
    expected: pd.DataFrame | None = None,
    extra_cols: dict[str, ExtraCol] | None = None,
    *,
    pool_over: Sequence[str] | None = None,
    sort_orders: Mapping[str, Sequence[Any]] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per-group rung means and paired contrast ``contrast[0] - contrast[1]`` (paired by ``pair_col``).

    Args:
        df: long results, one metric, columns ``group_cols + ["rung", pair_col, "value"]``
            (others ignored); rows whose rung is not in ``rungs`` are ignored.
        group_cols: columns defining one table row (e.g. ``["protocol", "env", "schedule"]``).
        pair_col: pairing column (``"seed"``, ``"eval_seed"``).
        expected: optional frame of every expected ``group_cols + ["rung", pair_col]`` cell
            (extra columns ignored; rungs outside ``rungs`` ignored). Its groups appear even
            with no data. If None, a group's expected cells are (pairs seen in it) × ``rungs``.
        extra_cols: ``{name: value or callable(group_rows: DataFrame) -> value}``, placed after
            the rung columns (callables get the group's input rows; empty if none).
        pool_over: if given, append :func:`pooled_rows` over these group columns.
        sort_orders: ``{col: order}`` overriding :data:`DEFAULT_ORDERS` for row order.

    Returns:
        ``(table, missing)``: table has columns ``group_cols + rungs + extras + ["delta",
        "half_width", "n"]``, one row per group, sorted; missing has columns ``group_cols +
        ["rung", pair_col]``, one row per expected cell absent (or NaN) in ``df``.

    Raises:
        ValueError: missing columns, several metrics, bad contrast, or duplicate
        (group, rung, pair) values.
    """
    rows, miss = _build(df, group_cols, pair_col, rungs, contrast, expected, extra_cols,
                        sort_orders)
    columns = [*group_cols, *rungs, *(extra_cols or {}), "delta", "half_width", "n"]
    table = _frame(rows, columns)
    if pool_over:
        pooled = pooled_rows(df, group_cols, pool_over, pair_col, rungs, contrast, expected,
                             extra_cols, sort_orders=sort_orders)
        table = pd.concat([table.astype(object), pooled.astype(object)], ignore_index=True)
        key = sort_key(group_cols, sort_orders)
        order = sorted(range(len(table)),
                       key=lambda i: key(tuple(norm_value(v) for v in table.loc[i, group_cols])))
        table = table.iloc[order].reset_index(drop=True).infer_objects()
        table["n"] = table["n"].astype("int64")
    missing = pd.DataFrame(miss, columns=[*group_cols, "rung", pair_col])
    return table, missing


def pooled_rows(
    df: pd.DataFrame,
    group_cols: list[str],
    pool_over: Sequence[str],
    pair_col: str,
    rungs: Sequence[str] = RUNGS,
    contrast: Sequence[str] = CONTRAST,
    expected: pd.DataFrame | None = None,
    extra_cols: dict[str, ExtraCol] | None = None,
    *,
    label: str = POOLED,
    sort_orders: Mapping[str, Sequence[Any]] | None = None,
) -> pd.DataFrame:
    """Rows pooled over ``pool_over`` (a subset of ``group_cols``), one per remaining group.

    A pooled pair is a (pooled group values, pair) combination, e.g. Act 1 pooled over
    ``["env", "schedule"]`` with ``pair_col="seed"`` gives n = 3·3·3 = 27 per protocol. Pooled
    columns hold ``label``. Same columns as :func:`rung_contrast_table`'s table; its missing
    cells are the per-group table's, so only the rows are returned.
    """
    bad = [c for c in pool_over if c not in group_cols]
    if bad:
        raise ValueError(f"pool_over columns {bad} are not group columns {group_cols}")

    def pool(frame: pd.DataFrame) -> pd.DataFrame:
        out = frame.copy()
        out[pair_col] = row_keys(frame, [*pool_over, pair_col])
        for c in pool_over:
            out[c] = label
        return out

    _check_input(df, group_cols, pair_col, rungs, contrast)
    exp = pool(expected) if expected is not None else None
    rows, _ = _build(pool(df), group_cols, pair_col, rungs, contrast, exp, extra_cols,
                     sort_orders)
    return _frame(rows, [*group_cols, *rungs, *(extra_cols or {}), "delta", "half_width", "n"])
