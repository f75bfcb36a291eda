"""Act 1 tables and figures: slow-tier ZOH skill at k=50 per cell and pooled, Δ(ttr) by horizon, two figures."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import pandas as pd

from analysis.tables import CONTRAST, END_SCHEDULES, POOLED, rung_contrast_table
from jobs.names import PROTOCOLS, RUNGS, SCHEDULES

HEADLINE = {"metric": "zoh_skill", "tier": "slow", "horizon": 50}
HORIZONS = (5, 15, 50)
HORIZON_SCHEDULES = END_SCHEDULES


def _select(df: pd.DataFrame, metric: str = HEADLINE["metric"], tier: str = HEADLINE["tier"],
            horizons=(HEADLINE["horizon"],)) -> pd.DataFrame:
    d = df[(df["stage"] == "evaluate") & (df["metric"] == metric) & (df["tier"] == tier)]
    return d[d["horizon"].astype(int).isin(list(horizons))]


def _expected(cells: pd.DataFrame | None, extra: dict) -> pd.DataFrame | None:
    if cells is None or cells.empty:
        return None
    exp = cells.copy()
    for col, values in extra.items():
        exp = exp.merge(pd.DataFrame({col: list(values)}), how="cross")
    return exp


def prediction_table(df: pd.DataFrame, cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Rows (protocol, env, schedule) + one pooled row per protocol (env=pooled, n = all pairs).

    Values: slow-tier zoh_skill at k=50; rung means over seeds; delta = F − F-blind paired by seed.
    `cells`: the planned evaluate cells (env, schedule, rung, seed) so absent ones are listed.
    """
    d = _select(df)
    exp = _expected(cells, {"protocol": PROTOCOLS})
    table, missing = rung_contrast_table(d, ["protocol", "env", "schedule"], "seed", RUNGS, CONTRAST, exp,
                                         pool_over=["env", "schedule"])
    return table, missing


def horizon_table(df: pd.DataFrame, cells: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Δ(ttr) in slow-tier zoh_skill per (protocol, schedule ∈ {periodic, jitter50}, k ∈ {5, 15, 50}),
    pooling the (env, seed) pairs of that protocol and schedule (9 on the paper grid)."""
    d = _select(df, horizons=HORIZONS)
    d = d[d["schedule"].isin(HORIZON_SCHEDULES)].copy()
    d["pair"] = d["env"].astype(str) + "/" + d["seed"].astype(str)
    exp = None
    if cells is not None and not cells.empty:
        c = cells[cells["schedule"].isin(HORIZON_SCHEDULES)].copy()
        c["pair"] = c["env"].astype(str) + "/" + c["seed"].astype(str)
        exp = _expected(c, {"protocol": PROTOCOLS, "horizon": HORIZONS})
    return rung_contrast_table(d, ["protocol", "schedule", "horizon"], "pair", RUNGS, CONTRAST, exp)


@contextmanager
def _protocol_panels(path: Path, ylabel: str):
    """One panel per protocol (shared y, zero line); saves the figure to `path` on exit."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PROTOCOLS), figsize=(10, 3.6), sharey=True)
    yield list(zip(axes, PROTOCOLS, strict=True))
    for ax, prot in zip(axes, PROTOCOLS, strict=True):
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_title(prot)
    axes[0].set_ylabel(ylabel)
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def dose_response_figure(table: pd.DataFrame, path: Path) -> Path:
    """Δ(ttr) ± half-width against schedule (periodic → jitter10 → jitter50), per env and protocol."""
    t = table[table["env"] != POOLED]
    order = list(SCHEDULES)
    with _protocol_panels(path, "Δ(ttr) slow-tier ZOH skill, k=50") as panels:
        for ax, prot in panels:
            for env, g in t[t["protocol"] == prot].groupby("env"):
                g = g.set_index("schedule").reindex([s for s in order if s in set(g["schedule"])])
                x = [order.index(s) for s in g.index]
                ax.errorbar(x, g["delta"], yerr=g["half_width"].fillna(0), marker="o", capsize=3, label=env)
            ax.set_xticks(range(3), order)
            ax.set_xlabel("schedule")
    return path


def skill_horizon_figure(df: pd.DataFrame, path: Path) -> Path:
    """Slow-tier zoh_skill against horizon k=1..50 per rung (mean over envs, schedules, seeds)."""
    d = _select(df, horizons=range(1, 51))
    with _protocol_panels(path, "slow-tier ZOH skill") as panels:
        for ax, prot in panels:
            g = d[d["protocol"] == prot]
            for rung in RUNGS:
                s = g[g["rung"] == rung].groupby(g["horizon"].astype(int))["value"].mean()
                if len(s):
                    ax.plot(s.index, s.values, label=rung)
            ax.set_xlabel("horizon k")
    return path
