"""Fine-tuning appendix table, per metric (slow tier, k=50), protocol, arm and env; positive always means "helped".

One row group per rollout arm (`aligned`, and `aligned_cutoff` when it ran or was planned), each against the
teacher-forced control: gate = arm − teacher_forced paired by (rung, schedule, seed), flagged when its interval
contains 0; Δ(ttr) = F − F-blind within the arm (jitter50, periodic, and `after` = both pooled, paired by
(schedule, seed)) and before fine-tuning (base Act 1 checkpoints, both schedules), paired by seed. The error
metric's differences are taken the other way round. Pooled rows: env = pooled. Selection counts (from the
finetune stage's `best_epoch` rows): runs of the arm and of teacher_forced, how many kept the base checkpoint
(epoch 0), and how many gate pairs kept it in both arms (their gate difference is exactly 0).
"""

from __future__ import annotations

import math

import pandas as pd

from analysis.act1 import ordinary
from analysis.stats import paired_t_interval
from analysis.tables import CONTRAST, END_SCHEDULES, POOLED
from jobs.names import ENVS, PROTOCOLS

METRICS = (("zoh_skill", +1.0), ("transition_mse", -1.0))   # sign that makes "positive = helped"
CONTROL = "teacher_forced"
ROLLOUT_ARMS = ("aligned", "aligned_cutoff")                  # each gets its rows against the control
GATE_ON = ["env", "rung", "schedule", "seed"]
CELL = ["env", "schedule", "rung", "seed", "arm"]
BASE_CELL = ["env", "schedule", "rung", "seed"]   # an Act 1 evaluation of a base checkpoint
BASE_ARM = "base (Act 1 evaluate)"                # how a missing base cell is named in the missing list
COLUMNS = ["metric", "protocol", "arm", "env", "gate", "gate_half_width", "gate_n", "gate_flag",
           "dttr_jitter50", "dttr_jitter50_half_width", "dttr_jitter50_n",
           "dttr_periodic", "dttr_periodic_half_width", "dttr_periodic_n",
           "dttr_after", "dttr_after_half_width", "dttr_after_n",
           "dttr_before", "dttr_before_half_width", "dttr_before_n",
           "runs", "base_kept", "runs_tf", "base_kept_tf", "both_base_kept"]


def _absent(d: pd.DataFrame, cells: pd.DataFrame, on: list[str], where: dict, arm: str | None = None) -> list[dict]:
    """The `cells` (columns `on`) with no finite value in `d`, as missing rows (`arm` names rows without one)."""
    finite = d[pd.to_numeric(d["value"], errors="coerce").notna()]
    have = set(map(tuple, finite[on].astype(str).values.tolist()))
    extra = {} if arm is None else {"arm": arm}
    return [{**where, **dict(zip(on, r, strict=True)), **extra}
            for r in cells[on].astype(str).values.tolist() if tuple(r) not in have]


def _select(df: pd.DataFrame, metric: str, protocol: str) -> pd.DataFrame:
    """Slow-tier k=50 evaluate rows of one metric and protocol, Act 1's latched control excluded."""
    df = ordinary(df)
    d = df[(df["stage"] == "evaluate") & (df["metric"] == metric) & (df["tier"] == "slow")
           & (df["protocol"] == protocol)]
    return d[d["horizon"].astype(int) == 50]


def _paired(d: pd.DataFrame, col: str, a: str, b: str, on: list[str], sign: float) -> tuple[float, float, int]:
    """sign * mean(a − b) over complete pairs (matched on `on`), its 95% half-width and n."""
    x = d[d[col] == a].set_index(on)["value"]
    y = d[d[col] == b].set_index(on)["value"]
    if x.index.has_duplicates or y.index.has_duplicates:
        raise ValueError(f"duplicate values for {col} in {on} — store bug?")
    both = x.index.intersection(y.index)
    both = [k for k in both if not (math.isnan(x[k]) or math.isnan(y[k]))]
    if not both:
        return math.nan, math.nan, 0
    iv = paired_t_interval(sign * x.loc[both].to_numpy(float), sign * y.loc[both].to_numpy(float))
    return iv.mean, iv.half_width, iv.n


def _base_kept(runs: pd.DataFrame | None, arm: str, env: str) -> dict[str, float]:
    """Selection counts of `arm` vs the control in `env` (or pooled); NaN without finetune-stage rows."""
    names = ("runs", "base_kept", "runs_tf", "base_kept_tf", "both_base_kept")
    if runs is None:
        return dict.fromkeys(names, math.nan)
    r = runs[runs["metric"] == "best_epoch"]
    r = r if env == POOLED else r[r["env"] == env]
    kept = {a: r[r["arm"] == a].set_index(GATE_ON)["value"].astype(float) == 0 for a in (arm, CONTROL)}
    for a, k in kept.items():
        if k.index.has_duplicates:
            raise ValueError(f"duplicate best_epoch rows for arm {a} in {GATE_ON} — store bug?")
    both = kept[arm].index.intersection(kept[CONTROL].index)
    return {"runs": len(kept[arm]), "base_kept": int(kept[arm].sum()), "runs_tf": len(kept[CONTROL]),
            "base_kept_tf": int(kept[CONTROL].sum()),
            "both_base_kept": int((kept[arm].loc[both] & kept[CONTROL].loc[both]).sum())}


def finetune_table(ft: pd.DataFrame, base: pd.DataFrame, expected: pd.DataFrame | None = None,
                   runs: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """ft: finetune-study evaluate rows (with `arm`); base: Act 1 evaluate rows of the base checkpoints.

    `expected`: planned finetune evaluate cells (env, schedule, rung, seed, arm); absent or NaN ones are
    returned in `missing` (per metric and protocol), never dropped silently, and so are the base
    checkpoints' Act 1 evaluations that Δ(ttr) before fine-tuning needs (F and F-blind, periodic and
    jitter50 cells of `expected`), with arm `BASE_ARM`. `runs`: the finetune
    stage's result rows (metric `best_epoch`), for the selection counts (NaN when not given).
    Rows for `aligned` always; for `aligned_cutoff` when it has rows or is expected.
    """
    expected = ordinary(expected)
    have_arms = set(ft["arm"].dropna()) if "arm" in ft.columns else set()
    if expected is not None and not expected.empty:
        have_arms |= set(expected["arm"].dropna())
    arms = [a for a in ROLLOUT_ARMS if a == "aligned" or a in have_arms]
    rows, missing = [], []
    for metric, sign in METRICS:
        for protocol in PROTOCOLS:
            f = _select(ft, metric, protocol)
            b = _select(base, metric, protocol)
            if expected is not None and not expected.empty:
                missing += _absent(f, expected[CELL], CELL, {"metric": metric, "protocol": protocol})
                # Δ(ttr) before fine-tuning reads the base checkpoints' Act 1 evaluations of the same cells
                base_cells = expected[expected["rung"].isin(CONTRAST) & expected["schedule"].isin(END_SCHEDULES)]
                missing += _absent(b, base_cells[BASE_CELL].drop_duplicates(), BASE_CELL,
                                   {"metric": metric, "protocol": protocol}, arm=BASE_ARM)
            envs = [e for e in ENVS if e in set(f["env"]) | set(b["env"])]
            for arm in arms:
                for env in [*envs, POOLED]:
                    fe = f if env == POOLED else f[f["env"] == env]
                    be = b if env == POOLED else b[b["env"] == env]
                    al = fe[fe["arm"] == arm]
                    gate = _paired(fe, "arm", arm, CONTROL, GATE_ON, sign)
                    j50 = _paired(al[al["schedule"] == "jitter50"], "rung", *CONTRAST, ["env", "seed"], sign)
                    per = _paired(al[al["schedule"] == "periodic"], "rung", *CONTRAST, ["env", "seed"], sign)
                    after = _paired(al[al["schedule"].isin(list(END_SCHEDULES))], "rung", *CONTRAST,
                                    ["env", "schedule", "seed"], sign)
                    before = _paired(be[be["schedule"].isin(list(END_SCHEDULES))], "rung", *CONTRAST,
                                     ["env", "schedule", "seed"], sign)
                    flag = "" if gate[2] < 2 else ("gate CI contains 0" if abs(gate[0]) <= gate[1] else "")
                    rows.append({"metric": metric, "protocol": protocol, "arm": arm, "env": env,
                                 "gate": gate[0], "gate_half_width": gate[1], "gate_n": gate[2], "gate_flag": flag,
                                 "dttr_jitter50": j50[0], "dttr_jitter50_half_width": j50[1],
                                 "dttr_jitter50_n": j50[2],
                                 "dttr_periodic": per[0], "dttr_periodic_half_width": per[1],
                                 "dttr_periodic_n": per[2],
                                 "dttr_after": after[0], "dttr_after_half_width": after[1], "dttr_after_n": after[2],
                                 "dttr_before": before[0], "dttr_before_half_width": before[1],
                                 "dttr_before_n": before[2], **_base_kept(runs, arm, env)})
    return pd.DataFrame(rows, columns=COLUMNS), pd.DataFrame(missing)
