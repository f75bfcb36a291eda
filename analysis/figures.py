"""Every report figure, one function per figure: ``(frames..., path) -> path`` (PNG), drawn in `analysis.style`.

Intervals are 95% t-intervals: of the paired delta where a table has one, of a rung mean over its seeds
elsewhere. Bands of learning curves are ±1 s.d. over runs. A function raises `FigureSkipped` when its
input is absent (no step metrics, no saved probe trajectories).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis.act1 import HEADLINE
from analysis.act2 import seed_means
from analysis.stats import paired_t_interval
from analysis.style import (
    ENV_COLORS,
    PROTOCOL_COLORS,
    REFERENCE_COLOR,
    RUNG_COLORS,
    TARGET_COLOR,
    FigureSkipped,
    band,
    legend_once,
    panels,
    rung_offsets,
    rung_points,
)
from analysis.tables import POOLED
from jobs.names import ENVS, PROTOCOLS, RUNGS, SCHEDULES, WORLDS

TRAJECTORIES = "trajectories.json"   # artifacts/probe/<key>/trajectories.json, written by the probe stage
TRAJECTORY_CELL = {"world": "causal", "schedule": "jitter50"}
REFRESH_STEPS = {"A": 37, "B": 44}


def mean_interval(values: Any) -> tuple[float, float]:
    """Mean of ``values`` (NaN dropped) and its 95% t half-width (NaN for fewer than two values)."""
    x = np.asarray(values, float)
    x = x[~np.isnan(x)]
    if not len(x):
        return math.nan, math.nan
    iv = paired_t_interval(x, np.zeros_like(x))
    return iv.mean, iv.half_width


def _present(values: Any, order: tuple[str, ...]) -> list[str]:
    seen = {str(v) for v in values}
    return [v for v in order if v in seen]


def schedule_axis(ax, schedules, title: str) -> None:
    """Schedules along x, in the given order, under `title`."""
    ax.set_xticks(range(len(schedules)), schedules)
    ax.set(title=title, xlabel="schedule")


def finish(axes: np.ndarray, ylabel: str) -> None:
    """The first panel's y label and the figure's one legend."""
    axes[0, 0].set_ylabel(ylabel)
    legend_once(axes)


# -- Act 1 -----------------------------------------------------------------------------------------------------
def dose_response_figure(table: pd.DataFrame, path: Path) -> Path:
    """Δ(ttr) ± half-width against schedule (periodic → jitter10 → jitter50), per env and protocol."""
    t = table[table["env"] != POOLED]
    with panels(path, 1, len(PROTOCOLS), size=(4.2, 3.4), sharey=True) as axes:
        for ax, prot in zip(axes[0], PROTOCOLS, strict=True):
            for i, env in enumerate(_present(t["env"], ENVS)):
                g = t[(t["protocol"] == prot) & (t["env"] == env)].set_index("schedule")
                g = g.reindex([s for s in SCHEDULES if s in g.index])
                x = np.array([SCHEDULES.index(s) for s in g.index]) + (i - 1) * 0.08
                ax.errorbar(x, g["delta"], yerr=g["half_width"].fillna(0), marker="o", capsize=3, label=env,
                            color=ENV_COLORS.get(env))
            ax.axhline(0, color="grey", lw=0.8)
            schedule_axis(ax, SCHEDULES, prot)
        finish(axes, "Δ(ttr) slow-tier ZOH skill, k=50")
    return path


def skill_horizon_figure(rows: pd.DataFrame, path: Path) -> Path:
    """Slow-tier zoh_skill against horizon k=1..50 per rung (mean over envs, schedules, seeds)."""
    d = rows[(rows["stage"] == "evaluate") & (rows["metric"] == HEADLINE["metric"]) & (rows["tier"] == HEADLINE["tier"])]
    with panels(path, 1, len(PROTOCOLS), size=(4.2, 3.4), sharey=True) as axes:
        for ax, prot in zip(axes[0], PROTOCOLS, strict=True):
            g = d[d["protocol"] == prot]
            for rung in RUNGS:
                s = g[g["rung"] == rung].groupby(g["horizon"].astype(int))["value"].mean()
                if len(s):
                    ax.plot(s.index, s.values, label=rung, color=RUNG_COLORS[rung])
            ax.axhline(0, color="grey", lw=0.8)
            ax.set(title=prot, xlabel="horizon k")
        axes[0, 0].set_ylabel("slow-tier ZOH skill")
        legend_once(axes)
    return path


def _curve_panels(curves: pd.DataFrame, metric: str, path: Path, ylabel: str, xlabel: str, by_rung: bool) -> Path:
    from matplotlib.ticker import MaxNLocator

    d = curves[curves["metric"] == metric] if not curves.empty else curves
    if d.empty:
        raise FigureSkipped(f"no `{metric}` step metrics in MLflow for these runs")
    envs = _present(d["env"], ENVS) or sorted(d["env"].astype(str).unique())
    with panels(path, 1, len(envs), size=(3.6, 3.0)) as axes:
        for ax, env in zip(axes[0], envs, strict=True):
            e = d[d["env"] == env]
            for label in (_present(e["rung"], RUNGS) if by_rung else [env]):
                g = e[e["rung"] == label] if by_rung else e
                s = g.groupby("step")["value"].agg(["mean", "std"]).fillna({"std": 0.0})
                color = RUNG_COLORS[label] if by_rung else ENV_COLORS.get(env, "#0072B2")
                band(ax, s.index, s["mean"], s["mean"] - s["std"], s["mean"] + s["std"], color,
                     label if by_rung else None)
            ax.set(title=env, xlabel=xlabel)
            steps = sorted(e["step"].unique())
            if len(steps) <= 5:    # a few epochs (one, on smoke): a tick on each, not 0.96 ... 1.04
                ax.set_xticks(steps)
                if len(steps) == 1:
                    ax.set_xlim(steps[0] - 1, steps[0] + 1)
            else:
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        axes[0, 0].set_ylabel(ylabel)
        legend_once(axes)
    return path


def sac_returns_figure(curves: pd.DataFrame, path: Path) -> Path:
    """SAC evaluation return against environment steps per env (mean ± s.d. over seeds)."""
    return _curve_panels(curves, "eval_return", path, "SAC evaluation return", "environment step", by_rung=False)


def model_loss_figure(curves: pd.DataFrame, path: Path) -> Path:
    """World-model validation loss against epoch per env and rung (mean ± s.d. over schedules and seeds)."""
    return _curve_panels(curves, "val_loss", path, "world-model validation loss", "epoch", by_rung=True)


# -- Act 2 -----------------------------------------------------------------------------------------------------
def control_figure(control: pd.DataFrame, reference: pd.DataFrame, path: Path) -> Path:
    """Mean return per rung and schedule (95% interval over evaluation seeds), the simulator reference as a line."""
    per_seed = seed_means(control, "control", ["env", "schedule", "rung"])
    ref = seed_means(reference, "reference_control", ["env"])
    envs = _present(per_seed["env"], ENVS)
    offsets = rung_offsets()
    with panels(path, 1, len(envs), size=(3.8, 3.2)) as axes:
        for ax, env in zip(axes[0], envs, strict=True):
            e = per_seed[per_seed["env"] == env]
            schedules = _present(e["schedule"], SCHEDULES)
            for rung in RUNGS:
                stats = [mean_interval(e[(e["schedule"] == s) & (e["rung"] == rung)]["value"]) for s in schedules]
                rung_points(ax, [i + offsets[rung] for i in range(len(schedules))], [m for m, _ in stats],
                            [h for _, h in stats], rung)
            r = ref[ref["env"] == env]["value"] if not ref.empty else []
            if len(r):
                m, h = mean_interval(r)
                ax.axhline(m, color=REFERENCE_COLOR, lw=1.2, ls="--", label="simulator reference")
                if not math.isnan(h):
                    ax.axhspan(m - h, m + h, color=REFERENCE_COLOR, alpha=0.12, lw=0)
            schedule_axis(ax, schedules, env)
        finish(axes, "mean episode return")
    return path


# -- Act 3 -----------------------------------------------------------------------------------------------------
def separation_figure(rows: pd.DataFrame, path: Path) -> Path:
    """Peak separation per rung (95% interval over seeds) beside the true target, per world, protocol, schedule."""
    d = rows[rows["stage"] == "probe"] if "stage" in rows.columns else rows
    worlds = _present(d["world"], WORLDS)
    offsets = rung_offsets([*RUNGS, "target"], width=0.6)
    with panels(path, len(worlds), len(PROTOCOLS), size=(4.0, 3.0), sharey="row") as axes:
        for row, world in enumerate(worlds):
            for col, prot in enumerate(PROTOCOLS):
                ax = axes[row, col]
                g = d[(d["world"] == world) & (d["protocol"] == prot)]
                schedules = _present(g["schedule"], SCHEDULES)
                for rung in RUNGS:
                    peak = g[(g["metric"] == "peak_separation") & (g["rung"] == rung)]
                    stats = [mean_interval(peak[peak["schedule"] == s]["value"]) for s in schedules]
                    rung_points(ax, [i + offsets[rung] for i in range(len(schedules))], [m for m, _ in stats],
                                [h for _, h in stats], rung, label=row == 0 and col == 0)
                tgt = g[g["metric"] == "target_separation"].drop_duplicates(["schedule", "seed"])
                stats = [mean_interval(tgt[tgt["schedule"] == s]["value"]) for s in schedules]
                ax.errorbar([i + offsets["target"] for i in range(len(schedules))], [m for m, _ in stats],
                            yerr=np.nan_to_num([h for _, h in stats]), fmt="D", color=TARGET_COLOR, capsize=3,
                            ms=5, label="target (true worlds)" if row == 0 and col == 0 else None)
                ax.set_xticks(range(len(schedules)), schedules)
                ax.set_title(f"{world} world, {prot}")
            axes[row, 0].set_ylabel("peak separation ‖v_A − v_B‖")
        legend_once(axes)
    return path


TRAJECTORY_ARRAYS = ("t", "true_A", "true_B", "pred_A", "pred_B")


def _readable(doc: object) -> bool:
    """A trajectories document: ``{"protocols": {protocol: {t, true_A, true_B, pred_A, pred_B}}}``, equal lengths."""
    protocols = doc.get("protocols") if isinstance(doc, Mapping) else None
    if not isinstance(protocols, Mapping) or not protocols:
        return False
    for tr in protocols.values():
        if not isinstance(tr, Mapping) or not all(isinstance(tr.get(a), list) for a in TRAJECTORY_ARRAYS):
            return False
        if len({len(tr[a]) for a in TRAJECTORY_ARRAYS}) != 1:
            return False
    return True


def _pick_trajectories(rows: pd.DataFrame, saved: Mapping[str, Mapping]) -> tuple[dict[str, Mapping], str]:
    """One saved probe job per rung, preferably of the causal / jitter50 cell, all of the same seed."""
    cells = rows[rows["key"].isin([k for k, doc in saved.items() if _readable(doc)])][["key", "world", "schedule", "rung", "seed"]].drop_duplicates("key")
    if cells.empty:
        raise FigureSkipped(f"no probe job saved its trajectories (`artifacts/probe/<key>/{TRAJECTORIES}`)")
    want = cells[(cells["world"] == TRAJECTORY_CELL["world"]) & (cells["schedule"] == TRAJECTORY_CELL["schedule"])]
    pick = want if not want.empty else cells[(cells["world"] == cells["world"].iloc[0])
                                             & (cells["schedule"] == cells["schedule"].iloc[0])]
    pick = pick[pick["seed"] == pick["seed"].min()]
    first = pick.iloc[0]
    chosen = {rung: saved[pick[pick["rung"] == rung]["key"].iloc[0]] for rung in _present(pick["rung"], RUNGS)}
    return chosen, f"{first['world']} world, {first['schedule']}, seed {int(first['seed'])}"


def trajectories_figure(rows: pd.DataFrame, saved: Mapping[str, Mapping], path: Path) -> Path:
    """One probe pair per rung and protocol: predicted velocity v[0] of worlds A and B against the true ones,
    the gate refresh steps (37 in A, 44 in B) marked. ``saved``: ``{probe key: trajectories.json content}``."""
    chosen, where = _pick_trajectories(rows, saved)
    protocols = [p for p in PROTOCOLS if any(p in doc.get("protocols", {}) for doc in chosen.values())]
    if not protocols:
        raise FigureSkipped(f"{TRAJECTORIES} holds no protocol")
    with panels(path, len(protocols), len(chosen), size=(3.6, 2.8), sharey=True,
                title=f"Act 3 probe pair 0 ({where}): velocity v[0]") as axes:
        for row, prot in enumerate(protocols):
            for col, (rung, doc) in enumerate(chosen.items()):
                ax, tr = axes[row, col], doc.get("protocols", {}).get(prot)
                if tr is None:
                    ax.set_axis_off()
                    continue
                refresh = {**REFRESH_STEPS, **doc.get("refresh", {})}
                ax.plot(tr["t"], tr["true_A"], color=TARGET_COLOR, lw=1.2, label="true A")
                ax.plot(tr["t"], tr["true_B"], color=TARGET_COLOR, lw=1.2, ls="--", label="true B")
                ax.plot(tr["t"], tr["pred_A"], color=RUNG_COLORS[rung], lw=1.4, label="predicted A")
                ax.plot(tr["t"], tr["pred_B"], color=RUNG_COLORS[rung], lw=1.4, ls="--", label="predicted B")
                for (world, step), style in zip(refresh.items(), (":", "-."), strict=False):
                    ax.axvline(step, color="grey", lw=1.0, ls=style, label=f"refresh {world} (step {step})")
                ax.set_title(f"{rung}, {prot}")
                ax.set_xlabel("step")
            axes[row, 0].set_ylabel("velocity v[0]")
        legend_once(axes)
    return path


# -- fine-tuning -----------------------------------------------------------------------------------------------
def gate_forest_figure(table: pd.DataFrame, path: Path) -> Path:
    """Forest plot of the gate (aligned − teacher_forced, positive = helped) ± 95% half-width per env and protocol."""
    metrics = list(dict.fromkeys(table["metric"]))
    with panels(path, 1, len(metrics), size=(4.4, 3.4), sharey=True) as axes:
        for ax, metric in zip(axes[0], metrics, strict=True):
            t = table[table["metric"] == metric]
            labels = []
            arm_col = t["arm"] if "arm" in t else pd.Series("aligned", index=t.index)
            for i, (prot, env, arm, gate, hw) in enumerate(zip(t["protocol"], t["env"], arm_col, t["gate"],
                                                               t["gate_half_width"], strict=True)):
                labels.append(f"{env} · {prot} · {arm}")
                ax.errorbar([gate], [i], xerr=[0 if math.isnan(hw) else hw], fmt="D" if env == POOLED else "o",
                            color=PROTOCOL_COLORS.get(prot), capsize=3, ms=5)
            ax.axvline(0, color="grey", lw=0.8)
            ax.set_yticks(range(len(labels)), labels)
            ax.invert_yaxis()
            ax.set(title=f"gate, {metric}", xlabel="arm − teacher_forced (positive = helped)")
    return path


# -- Verdicts ---------------------------------------------------------------------------------------------------
VERDICT_COLORS = {"holds": "#009E73", "fails": "#D55E00", "undecided": "#E69F00", "not run": "#999999"}
VERDICT_CLIP = 8.0    # |x| beyond this many bounds is drawn at the edge with an arrow (the table has the value)
LABEL_CHARS = 74


def _short(text: str, n: int = LABEL_CHARS) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[: n - 1] + "…"


def forest_rows(table: pd.DataFrame) -> pd.DataFrame:
    """What `verdicts_figure` draws, one row per verdict in table order: ``label`` (prediction · setting, shortened;
    "[own units]" where a row has numbers but its bound is not a finite positive number), ``verdict``, ``color``, and ``x``, ``low``,
    ``high``: the estimate and interval divided by the bound (in the row's own units without one; NaN where the
    table has none). Columns other than prediction, setting, verdict, estimate, low, high and bound are ignored."""
    out = []
    for _, row in table.iterrows():
        bound = pd.to_numeric(row.get("bound"), errors="coerce")
        scaled = bool(pd.notna(bound) and math.isfinite(bound) and bound > 0)
        setting = row.get("setting")
        label = str(row["prediction"]) + (f" · {setting}" if isinstance(setting, str) and setting else "")
        values = {c: float(v) / (bound if scaled else 1.0) if pd.notna(v := pd.to_numeric(row.get(c), errors="coerce"))
                  else math.nan for c in ("estimate", "low", "high")}
        verdict = str(row["verdict"])
        unscaled = not scaled and any(math.isfinite(v) for v in values.values())   # a number, but not in bounds
        out.append({"label": _short(label) + (" [own units]" if unscaled else ""), "verdict": verdict,
                    "color": VERDICT_COLORS.get(verdict, "#333333"), "x": values["estimate"], "low": values["low"],
                    "high": values["high"], "scaled": scaled})
    return pd.DataFrame(out, columns=["label", "verdict", "color", "x", "low", "high", "scaled"])


def verdicts_figure(table: pd.DataFrame, path: Path) -> Path:
    """Forest plot of every verdict (`forest_rows`), one line per prediction in table order: its estimate (dot) and
    interval (line) in units of its own bound, so every row's ±bound band is the shaded −1..1; coloured by verdict,
    the verdict word at the right. The axis spans the widest interval (at least ±2, at most ±`VERDICT_CLIP` bounds);
    an interval past it ends in an arrow at the edge."""
    if table is None or table.empty:
        raise FigureSkipped("no verdicts")
    if (table["verdict"] == "not run").all():
        raise FigureSkipped("no verdict has a result yet")
    rows = forest_rows(table)
    n = len(rows)
    spread = rows[["x", "low", "high"]].abs().to_numpy(float)
    spread = spread[np.isfinite(spread)]
    edge = min(VERDICT_CLIP, max(2.0, 1.1 * float(spread.max()) if len(spread) else 2.0))   # ±bound always wide
    with panels(path, 1, 1, size=(11.5, 0.9 + 0.3 * n)) as axes:
        ax = axes[0, 0]
        ax.axvspan(-1, 1, color="#0072B2", alpha=0.10, lw=0, label="±bound")
        ax.axvline(0, color="grey", lw=0.8)
        for i, r in rows.iterrows():
            if math.isfinite(r["low"]) and math.isfinite(r["high"]):
                a, b = max(r["low"], -edge), min(r["high"], edge)
                if a <= b:
                    ax.plot([a, b], [i, i], color=r["color"], lw=2.2, solid_capstyle="butt")
                if r["low"] < -edge:
                    ax.plot([-edge], [i], marker="<", color=r["color"], ms=6)
                if r["high"] > edge:
                    ax.plot([edge], [i], marker=">", color=r["color"], ms=6)
            if math.isfinite(r["x"]):
                ax.plot([min(max(r["x"], -edge), edge)], [i], "o", color=r["color"], ms=6,
                        markeredgecolor="white", markeredgewidth=0.6)
            ax.annotate(r["verdict"], xy=(1.0, i), xycoords=("axes fraction", "data"), xytext=(6, 0),
                        textcoords="offset points", va="center", color=r["color"], fontweight="bold")
        for verdict, color in VERDICT_COLORS.items():
            ax.plot([], [], "o", color=color, label=verdict)
        ax.set_yticks(range(n), rows["label"].tolist())
        ax.set_ylim(n - 0.5, -0.5)
        ax.set_xlim(-edge - 0.3, edge + 0.3)
        ax.grid(axis="y", alpha=0.0)
        ax.set_xlabel("estimate and interval, in units of each prediction's bound (shaded: within ±bound)")
        ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=5)
    return path

__all__ = ["TRAJECTORIES", "VERDICT_COLORS", "control_figure", "dose_response_figure", "gate_forest_figure",
           "model_loss_figure", "sac_returns_figure", "separation_figure", "skill_horizon_figure",
           "trajectories_figure", "forest_rows", "verdicts_figure"]
