"""Fine-tuning appendix table, per metric (slow tier, k=50), protocol and env; positive always means "helped".

gate = aligned − teacher_forced paired by (rung, schedule, seed), flagged when its interval contains 0;
Δ(ttr) = F − F-blind within the aligned arm (jitter50, periodic) and before fine-tuning (base Act 1 checkpoints),
paired by seed. The error metric's differences are taken the other way round. Pooled rows: env = pooled.
"""

from __future__ import annotations

import math

import pandas as pd

from analysis.stats import paired_t_interval
from analysis.tables import CONTRAST, END_SCHEDULES, POOLED
from jobs.names import ENVS, PROTOCOLS

METRICS = (("zoh_skill", +1.0), ("transition_mse", -1.0))   # sign that makes "positive = helped"
COLUMNS = ["metric", "protocol", "env", "gate", "gate_half_width", "gate_n", "gate_flag",
           "dttr_jitter50", "dttr_jitter50_half_width", "dttr_jitter50_n",
           "dttr_periodic", "dttr_periodic_half_width", "dttr_periodic_n",
           "dttr_before", "dttr_before_half_width", "dttr_before_n"]


def _select(df: pd.DataFrame, metric: str, protocol: str) -> pd.DataFrame:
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


def finetune_table(ft: pd.DataFrame, base: pd.DataFrame, expected: pd.DataFrame | None = None
                   ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """ft: finetune-study evaluate rows (with `arm`); base: Act 1 evaluate rows of the base checkpoints.

    `expected`: planned finetune evaluate cells (env, schedule, rung, seed, arm); absent ones are
    returned in `missing` (per metric and protocol), never dropped silently.
    """
    rows, missing = [], []
    for metric, sign in METRICS:
        for protocol in PROTOCOLS:
            f = _select(ft, metric, protocol)
            b = _select(base, metric, protocol)
            if expected is not None and not expected.empty:
                have = set(map(tuple, f[["env", "schedule", "rung", "seed", "arm"]].astype(str).values.tolist()))
                for r in expected[["env", "schedule", "rung", "seed", "arm"]].astype(str).values.tolist():
                    if tuple(r) not in have:
                        missing.append({"metric": metric, "protocol": protocol, **dict(zip(
                            ["env", "schedule", "rung", "seed", "arm"], r, strict=True))})
            envs = [e for e in ENVS if e in set(f["env"]) | set(b["env"])]
            for env in [*envs, POOLED]:
                fe = f if env == POOLED else f[f["env"] == env]
                be = b if env == POOLED else b[b["env"] == env]
                al = fe[fe["arm"] == "aligned"]
                gate = _paired(fe, "arm", "aligned", "teacher_forced", ["env", "rung", "schedule", "seed"], sign)
                j50 = _paired(al[al["schedule"] == "jitter50"], "rung", *CONTRAST, ["env", "seed"], sign)
                per = _paired(al[al["schedule"] == "periodic"], "rung", *CONTRAST, ["env", "seed"], sign)
                before = _paired(be[be["schedule"].isin(list(END_SCHEDULES))], "rung", *CONTRAST,
                                 ["env", "schedule", "seed"], sign)
                flag = "" if gate[2] < 2 else ("gate CI contains 0" if abs(gate[0]) <= gate[1] else "")
                rows.append({"metric": metric, "protocol": protocol, "env": env,
                             "gate": gate[0], "gate_half_width": gate[1], "gate_n": gate[2], "gate_flag": flag,
                             "dttr_jitter50": j50[0], "dttr_jitter50_half_width": j50[1], "dttr_jitter50_n": j50[2],
                             "dttr_periodic": per[0], "dttr_periodic_half_width": per[1], "dttr_periodic_n": per[2],
                             "dttr_before": before[0], "dttr_before_half_width": before[1],
                             "dttr_before_n": before[2]})
    return pd.DataFrame(rows, columns=COLUMNS), pd.DataFrame(missing)
