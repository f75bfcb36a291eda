"""The one matplotlib style of the report: Agg backend, a colour-blind-safe palette (Okabe-Ito), the rung ladder
always in the same colours, markers and order (A-ZOH, F-blind, F), and a `panels` context that saves a figure.

A figure function that cannot draw (its input is absent) raises :class:`FigureSkipped` with a one-line note.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from jobs.names import ENVS, PROTOCOLS, RUNGS

# Okabe & Ito (2008), "Color Universal Design": distinguishable under the common colour-vision deficiencies
OKABE_ITO = ("#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#000000")
RUNG_COLORS: dict[str, str] = dict(zip(RUNGS, ("#999999", "#0072B2", "#D55E00"), strict=True))
RUNG_MARKERS: dict[str, str] = dict(zip(RUNGS, ("s", "^", "o"), strict=True))
ENV_COLORS: dict[str, str] = dict(zip(ENVS, ("#009E73", "#E69F00", "#CC79A7"), strict=True))
PROTOCOL_COLORS: dict[str, str] = dict(zip(PROTOCOLS, ("#0072B2", "#D55E00"), strict=True))
TARGET_COLOR = "#000000"
REFERENCE_COLOR = "#009E73"
DPI = 120
RC = {"axes.spines.top": False, "axes.spines.right": False, "axes.grid": True,
      "grid.alpha": 0.3, "font.size": 9, "axes.titlesize": 10, "legend.fontsize": 8, "legend.frameon": False}


class FigureSkipped(Exception):
    """A figure whose input is absent; the message is the note shown in its place."""


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from cycler import cycler
    return plt, {**RC, "axes.prop_cycle": cycler(color=list(OKABE_ITO))}


@contextmanager
def panels(path: Path, rows: int = 1, cols: int = 1, *, size: tuple[float, float] = (3.6, 3.0),
           sharey: bool | str = False, sharex: bool | str = False, title: str | None = None) -> Iterator[np.ndarray]:
    """A ``rows`` × ``cols`` grid of axes (a 2-D array) in the house style; saved to ``path`` (PNG) on exit."""
    plt, rc = _pyplot()
    with plt.rc_context(rc):
        fig, axes = plt.subplots(rows, cols, figsize=(size[0] * cols, size[1] * rows), squeeze=False,
                                 sharey=sharey, sharex=sharex)
        try:
            yield axes
            if title:
                fig.suptitle(title)
            fig.tight_layout()
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path, dpi=DPI)
        finally:
            plt.close(fig)


def rung_offsets(rungs: Sequence[str] = RUNGS, width: float = 0.5) -> dict[str, float]:
    """x offsets that place the rungs side by side around each category, in ladder order."""
    steps = np.linspace(-width / 2, width / 2, len(rungs)) if len(rungs) > 1 else np.zeros(1)
    return dict(zip(rungs, steps.tolist(), strict=True))


def rung_points(ax: Any, x: Sequence[float], mean: Sequence[float], half_width: Sequence[float] | None,
                rung: str, label: bool = True) -> None:
    """Points of one rung with their intervals (NaN half-widths drawn without a bar)."""
    yerr = None if half_width is None else np.nan_to_num(np.asarray(half_width, float), nan=0.0)
    ax.errorbar(x, mean, yerr=yerr, fmt=RUNG_MARKERS.get(rung, "o"), color=RUNG_COLORS.get(rung, "#333333"),
                capsize=3, ms=5, lw=1.2, label=rung if label else None)


def band(ax: Any, x: Sequence[float], mean: Sequence[float], low: Sequence[float], high: Sequence[float],
         color: str, label: str | None = None) -> None:
    """A mean line with a shaded band (a single point is drawn as a marker with a bar)."""
    x, mean = np.asarray(x, float), np.asarray(mean, float)
    if len(x) == 1:
        ax.errorbar(x, mean, yerr=[mean - np.asarray(low, float), np.asarray(high, float) - mean], fmt="o",
                    color=color, capsize=3, label=label)
        return
    ax.plot(x, mean, color=color, lw=1.4, label=label)
    ax.fill_between(x, low, high, color=color, alpha=0.2, lw=0)


def legend_once(axes: np.ndarray) -> None:
    """One legend for the figure, right of the first row, from the first panel that has labelled artists."""
    for ax in axes.flat:
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            axes[0, -1].legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0))
            return
