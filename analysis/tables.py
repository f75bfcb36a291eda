"""Paired rung-contrast tables over a long results frame (one metric, one value per group, rung and pair).

`rung_contrast_table` gives one row per group: ``group_cols | <rung> means | extras | delta | half_width | n``,
delta = mean of ``contrast[0] - contrast[1]`` over the complete pairs (paired t-interval), n = complete pairs;
and ``missing``: every expected (group, rung, pair) cell absent or NaN in the data. `pooled_rows` pools groups.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from analysis.stats import paired_t_interval
from jobs.names import ARMS, ENVS, PROTOCOLS, RUNGS, SCHEDULES, STUDIES, TIERS, WORLDS

CONTRAST: tuple[str, str] = ("F", "F-blind")
POOLED = "pooled"
END_SCHEDULES: tuple[str, str] = (SCHEDULES[0], SCHEDULES[-1])   # periodic and the widest jitter

#: Display order of the vocabulary; values not listed sort after these (numbers, then text).
DEFAULT_ORDERS: dict[str, tuple[str, ...]] = {"study": STUDIES, "protocol": PROTOCOLS, "env": ENVS, "world": WORLDS,
                                              "schedule": SCHEDULES, "rung": RUNGS, "tier": TIERS, "arm": ARMS}
KEYS = ["group", "rung", "pair"]   # a cell, as codes: group and pair are positions in their sorted value lists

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
    """Key function for tuples of values of ``cols``: vocabulary order, numbers, text, "pooled", null."""
    merged = {**DEFAULT_ORDERS, **(orders or {})}
    return lambda key: tuple(_rank(c, v, merged) for c, v in zip(cols, key, strict=True))


def row_keys(df: pd.DataFrame, cols: Sequence[str]) -> list[Key]:
    """Row-wise normalized key tuples, shape (len(df),)."""
    if not cols:
        return [()] * len(df)
    columns = [df[c].tolist() for c in cols]
    return [tuple(norm_value(v) for v in row) for row in zip(*columns, strict=True)]


def sort_rows(df: pd.DataFrame, cols: Sequence[str], orders: Mapping[str, Sequence[Any]] | None = None
              ) -> pd.DataFrame:
    """``df``'s rows ordered by :func:`sort_key` of their normalized ``cols`` values, index reset."""
    key = sort_key(cols, orders)
    keys = row_keys(df, cols)
    return df.iloc[sorted(range(len(df)), key=lambda i: key(keys[i]))].reset_index(drop=True)


def _check_input(df: pd.DataFrame, group_cols: Sequence[str], pair_col: str,
                 rungs: Sequence[str], contrast: Sequence[str]) -> None:
    absent = [c for c in [*group_cols, "rung", pair_col, "value"] if c not in df.columns]
    if absent:
        raise ValueError(f"results frame lacks columns {absent}")
    if len(contrast) != 2 or any(r not in rungs for r in contrast):
        raise ValueError(f"contrast {tuple(contrast)} must be two of rungs {tuple(rungs)}")
    if "metric" in df.columns:
        metrics = sorted({str(m) for m in df["metric"].dropna().unique()})
        if len(metrics) > 1:
            raise ValueError(f"results frame must hold one metric, got {metrics}")


def _cells(df: pd.DataFrame, group_cols: Sequence[str], pair_col: str, rungs: Sequence[str]) -> pd.DataFrame:
    """Normalized (group tuple, rung, pair) of ``df``'s rows of the ladder ``rungs``; index = row positions."""
    cells = pd.DataFrame({"group": pd.Series(row_keys(df, group_cols), dtype=object),
                          "rung": pd.Series([norm_value(r) for r in df["rung"].tolist()], dtype=object),
                          "pair": pd.Series([norm_value(p) for p in df[pair_col].tolist()], dtype=object)})
    return cells[cells["rung"].isin(list(rungs))]


def _encode(values: Iterable[Hashable], key: Callable[[Hashable], tuple]) -> tuple[list, dict[Hashable, int]]:
    """Distinct ``values`` in ``key`` order, and each one's position in that list."""
    ordered = sorted(set(values), key=key)
    return ordered, {v: i for i, v in enumerate(ordered)}


def _build(df: pd.DataFrame, group_cols: Sequence[str], pair_col: str, rungs: Sequence[str],
           contrast: Sequence[str], expected: pd.DataFrame | None,
           extra_cols: Mapping[str, ExtraCol] | None, sort_orders: Mapping[str, Sequence] | None
           ) -> tuple[list[dict[str, Any]], list[tuple]]:
    _check_input(df, group_cols, pair_col, rungs, contrast)
    df = df.reset_index(drop=True)
    data = _cells(df, group_cols, pair_col, rungs)
    dups = data[data.duplicated(KEYS)]
    if len(dups):
        shown = "; ".join(f"{dict(zip(group_cols, g, strict=True))} rung={r} {pair_col}={p}"
                          for g, r, p in dups[KEYS].head(5).itertuples(index=False))
        raise ValueError(f"{len(dups)} duplicate (group, rung, {pair_col}) values — store bug? e.g. {shown}")
    if expected is not None:
        absent = [c for c in [*group_cols, "rung", pair_col] if c not in expected.columns]
        if absent:
            raise ValueError(f"expected frame lacks columns {absent}")
        want = _cells(expected.reset_index(drop=True), group_cols, pair_col, rungs).drop_duplicates(KEYS)
    else:   # a group's expected cells: the pairs seen in it × rungs
        want = data[["group", "pair"]].drop_duplicates().merge(pd.DataFrame({"rung": list(rungs)}), how="cross")

    # code groups and pairs by their display position: from here on every key is a plain int or rung
    pair_key = sort_key([pair_col], sort_orders)
    groups, group_code = _encode([*data["group"], *want["group"]], sort_key(group_cols, sort_orders))
    pairs, pair_code = _encode([*data["pair"], *want["pair"]], lambda p: pair_key((p,)))
    for frame in (data, want):
        frame["group"] = [group_code[g] for g in frame["group"]]
        frame["pair"] = [pair_code[p] for p in frame["pair"]]
    data["value"] = df["value"].to_numpy(dtype=float)[data.index]
    present = data[data["value"].notna()]

    complete = (present.pivot(index=["group", "pair"], columns="rung", values="value")
                .reindex(columns=list(contrast)).dropna().sort_index())
    # the contrast rungs' means over the complete pairs delta is computed from (their difference is
    # delta). A group with no complete pair: a contrast rung's mean over all its values only while the
    # other contrast rung has none there (two means of different pairs side by side would read as a
    # contrast). Another rung's over all its values. Rows kept in input order: the same sums as before
    in_pair = pd.MultiIndex.from_frame(present[["group", "pair"]]).isin(complete.index)
    contrasted = present[present["rung"].isin(list(contrast))]
    one_sided = contrasted.groupby("group")["rung"].nunique() == 1                  # only one contrast rung yet
    alone = present["group"].map(lambda g: bool(one_sided.get(g, False))) & \
        ~present["group"].isin(complete.index.get_level_values("group"))
    used = present[~present["rung"].isin(list(contrast)) | in_pair | alone]
    means = (used.groupby(["group", "rung"])["value"].agg(lambda s: float(np.mean(s.to_numpy())))
             .unstack("rung").reindex(index=range(len(groups)), columns=list(rungs)))
    intervals = {g: paired_t_interval(p[contrast[0]].to_numpy(), p[contrast[1]].to_numpy())
                 for g, p in complete.groupby(level="group")}
    row_index = data.groupby("group").groups
    rows = []
    for g, values in enumerate(groups):
        row: dict[str, Any] = dict(zip(group_cols, values, strict=True))
        row.update({r: float(means.at[g, r]) for r in rungs})
        sub = df.iloc[list(row_index.get(g, []))]
        row.update({name: spec(sub) if callable(spec) else spec for name, spec in (extra_cols or {}).items()})
        pi = intervals.get(g)
        row.update(delta=pi.mean if pi else math.nan, half_width=pi.half_width if pi else math.nan,
                   n=pi.n if pi else 0)
        rows.append(row)

    lacking = want.merge(present[KEYS], on=KEYS, how="left", indicator=True)
    lacking = lacking[lacking["_merge"] == "left_only"]
    miss = [(*groups[g], r, pairs[p]) for g, r, p in lacking[KEYS].itertuples(index=False)]
    return rows, sorted(miss, key=sort_key([*group_cols, "rung", pair_col], sort_orders))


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
    """Per-group rung means and the paired contrast ``contrast[0] - contrast[1]`` (paired by ``pair_col``).

    Rows of other rungs are ignored. ``expected``: every expected ``group_cols + ["rung", pair_col]`` cell
    (its groups appear even without data); None: a group's pairs seen × ``rungs``. ``extra_cols``: ``{name:
    value or callable(the group's input rows)}``, placed after the rung columns. ``pool_over``: append
    :func:`pooled_rows` over these group columns. ``sort_orders`` overrides :data:`DEFAULT_ORDERS`.
    Returns ``(table, missing)`` (columns ``group_cols + rungs + extras + [delta, half_width, n]`` and
    ``group_cols + [rung, pair_col]``). ValueError on absent columns, several metrics, a bad contrast or
    duplicate (group, rung, pair) rows.
    """
    rows, miss = _build(df, group_cols, pair_col, rungs, contrast, expected, extra_cols, sort_orders)
    table = _frame(rows, [*group_cols, *rungs, *(extra_cols or {}), "delta", "half_width", "n"])
    if pool_over:
        pooled = pooled_rows(df, group_cols, pool_over, pair_col, rungs, contrast, expected,
                             extra_cols, sort_orders=sort_orders)
        both = pd.concat([table.astype(object), pooled.astype(object)], ignore_index=True)
        table = sort_rows(both, group_cols, sort_orders).infer_objects()
        table["n"] = table["n"].astype("int64")
    return table, pd.DataFrame(miss, columns=[*group_cols, "rung", pair_col])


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
    """Rows pooled over ``pool_over`` (a subset of ``group_cols``, which then hold ``label``): a pooled pair is
    a (pooled values, pair) combination, e.g. Act 1 pooled over env and schedule has n = 3·3·3 seeds = 27."""
    bad = [c for c in pool_over if c not in group_cols]
    if bad:
        raise ValueError(f"pool_over columns {bad} are not group columns {group_cols}")

    def pool(frame: pd.DataFrame) -> pd.DataFrame:
        return frame.assign(**{pair_col: row_keys(frame, [*pool_over, pair_col])}, **dict.fromkeys(pool_over, label))

    _check_input(df, group_cols, pair_col, rungs, contrast)
    exp = pool(expected) if expected is not None else None
    rows, _ = _build(pool(df), group_cols, pair_col, rungs, contrast, exp, extra_cols, sort_orders)
    return _frame(rows, [*group_cols, *rungs, *(extra_cols or {}), "delta", "half_width", "n"])
