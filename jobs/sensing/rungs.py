"""The capacity-matched ladder of rungs: which schedule features a rung's token carries."""

from __future__ import annotations

import torch

from jobs.names import RUNGS, check


def check_rung(rung: str) -> str:
    return check("rung", rung, RUNGS)


def token_dim(rung: str, n_channels: int, n_actions: int) -> int:
    """A-ZOH: held obs + action. F-blind and F: held obs, staleness, ttr, action (same width)."""
    check_rung(rung)
    return n_channels + n_actions if rung == "A-ZOH" else 3 * n_channels + n_actions


def encode(rung: str, held_n: torch.Tensor, stale: torch.Tensor, ttr: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Token of every step: (..., T, token_dim). F-blind zeroes the ttr slot rather than removing it."""
    check_rung(rung)
    if rung == "A-ZOH":
        return torch.cat([held_n, actions], dim=-1)
    if rung == "F-blind":
        ttr = torch.zeros_like(ttr)
    return torch.cat([held_n, stale, ttr, actions], dim=-1)
