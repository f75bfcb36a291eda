"""Act 3 paired-world probe table from probe rows: ``peak_separation`` per (protocol, world, schedule, rung,
seed) and ``target_separation``, a property of the world that every rung's probe job of a seed reports."""

from __future__ import annotations

import math
from collections.abc import Hashable

import numpy as np
import pandas as pd

from analysis.tables import CONTRAST, norm_value, row_keys, rung_contrast_table, sort_key
from jobs.names import PROTOCOLS, RUNGS

GROUP = ["protocol", "world", "schedule"]
ERRORS = [f"{r} err" for r in RUNGS]   # each rung's mean minus the target: signed, so an overshoot shows as > 0
COLUMNS = [*GROUP, *RUNGS, "target", *ERRORS, "delta", "half_width", "n"]


def _expected(expected_cells: pd.DataFrame | None) -> pd.DataFrame | None:
    """Expected (protocol, world, schedule, rung, seed) cells; a frame without ``protocol``
    (training cells) is crossed with both protocols, one without ``rung`` with all rungs."""
    if expected_cells is None:
        return None
    exp = expected_cells.copy()
    if "protocol" not in exp.columns:
        exp = exp.merge(pd.DataFrame({"protocol": list(PROTOCOLS)}), how="cross")
    if "rung" not in exp.columns:
        exp = exp.merge(pd.DataFrame({"rung": list(RUNGS)}), how="cross")
    need = [*GROUP, "rung", "seed"]
    absent = [c for c in need if c not in exp.columns]
    if absent:
        raise ValueError(f"expected_cells lacks columns {absent}")
    return exp[need].drop_duplicates().reset_index(drop=True)


def _targets(tgt: pd.DataFrame) -> dict[tuple, dict[Hashable, float]]:
    """{(protocol, world, schedule): {seed: target}}; raises if rungs disagree or rows repeat."""
    out: dict[tuple, dict[Hashable, float]] = {}
    seen: set[tuple] = set()
    groups = row_keys(tgt, GROUP)
    rungs = [norm_value(r) for r in tgt["rung"].tolist()]
    seeds = [norm_value(s) for s in tgt["seed"].tolist()]
    for g, r, s, v in zip(groups, rungs, seeds, tgt["value"].to_numpy(float), strict=True):
        if (g, r, s) in seen:
            raise ValueError(f"duplicate target_separation for {g} rung={r} seed={s} — store bug?")
        seen.add((g, r, s))
        if math.isnan(v):
            continue
        per_seed = out.setdefault(g, {})
        if s in per_seed and not math.isclose(per_seed[s], v, rel_tol=1e-6, abs_tol=1e-9):
            raise ValueError(f"target_separation differs across rungs for {g} seed={s}: "
                             f"{per_seed[s]} vs {v}")
        per_seed.setdefault(s, float(v))
    return out


def act3_probe_table(df_probe: pd.DataFrame, expected_cells: pd.DataFrame | None = None
                     ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Probe table: per (protocol, world, schedule) rung means of ``peak_separation`` over seeds,
    ``target`` = mean over seeds of ``target_separation``, ``<rung> err`` = that rung's mean - target (the error
    against the true separation, signed: > 0 an overshoot; under reveal, where the target is 0, the spurious
    separation itself), ``delta`` = F − F-blind paired by
    seed with its 95% ``half_width`` and ``n`` complete seed pairs.

    Args:
        df_probe: long results rows (other stages and metrics are ignored), columns
            ``protocol, world, schedule, rung, seed, metric, value`` at least.
        expected_cells: optional expected cells, columns ``world, schedule, seed`` plus
            optionally ``protocol`` and ``rung`` (crossed with all values when absent).

    Returns:
        ``(table, missing)``: table columns exactly :data:`COLUMNS`, sorted by protocol
        (cutoff, sensor_faithful), world (reveal, causal), schedule (periodic, jitter10,
        jitter50). ``missing`` columns ``protocol, world, schedule, rung, seed``: absent
        ``peak_separation`` cells, plus ``rung="target"`` rows for a (group, seed) that has
        probe cells (or is expected) but no target value.
    """
    df = df_probe
    if "stage" in df.columns:
        df = df[df["stage"].isna() | (df["stage"] == "probe")]
    peak = df[df["metric"] == "peak_separation"]
    tgt = df[df["metric"] == "target_separation"]
    exp = _expected(expected_cells)
    table, missing = rung_contrast_table(peak, GROUP, "seed", RUNGS, CONTRAST, exp)

    targets = _targets(tgt)
    gkeys = row_keys(table, GROUP)
    table.insert(len(GROUP) + len(RUNGS), "target",
                 [float(np.mean(list(targets[g].values()))) if targets.get(g) else math.nan
                  for g in gkeys])
    for rung, err in zip(RUNGS, ERRORS, strict=True):
        table[err] = table[rung] - table["target"]

    want: set[tuple] = set()  # (group, seed) that should have a target
    for frame in [peak] + ([exp] if exp is not None else []):
        want.update((g, s) for g, s in zip(row_keys(frame, GROUP),
                                           [norm_value(x) for x in frame["seed"].tolist()],
                                           strict=True))
    lacking = [(*g, "target", s) for g, s in want if s not in targets.get(g, {})]
    if lacking:
        cols = [*GROUP, "rung", "seed"]
        rows = [tuple(r) for r in missing.itertuples(index=False)] + lacking
        key = sort_key(cols)
        missing = pd.DataFrame(sorted(((*(norm_value(v) for v in r),) for r in rows), key=key),
                               columns=cols)
    return table[COLUMNS], missing
