"""Observation and action sizes of the Act 1 envs and their tier ranges (see `jobs.envs.mujoco` for the
index semantics). Imports neither MuJoCo nor gymnasium, so the profile can validate against it."""

from __future__ import annotations

OBS_DIM: dict[str, int] = {"Ant-v4": 27, "HalfCheetah-v4": 17, "Walker2d-v4": 17}
ACT_DIM: dict[str, int] = {"Ant-v4": 8, "HalfCheetah-v4": 6, "Walker2d-v4": 6}

# [start, stop) observation ranges of the non-fast tiers; every other channel is fast.
TIER_RANGES: dict[str, dict[str, tuple[int, int]]] = {
    "Ant-v4": {"medium": (0, 5), "slow": (13, 19)},          # z + quaternion; qvel[0:6]
    "HalfCheetah-v4": {"medium": (0, 2), "slow": (8, 11)},   # rootz, rooty; qvel[0:3]
    "Walker2d-v4": {"medium": (0, 2), "slow": (8, 11)},      # rootz, rooty; clip(qvel[0:3])
}


def channel_tier(env: str, channel: int) -> str:
    """The tier of observation `channel` of `env` ("fast" outside every range)."""
    for tier, (lo, hi) in TIER_RANGES[env].items():
        if lo <= channel < hi:
            return tier
    return "fast"
