"""Episode datasets, splits, normalization and model inputs shared by every study.

A `Dataset` holds full-rate states, actions and the refresh mask of each episode (padded to the
longest). Held values, staleness and ttr are derived from it (`features`), never stored twice.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jobs import seeds
from jobs.atomic import atomic_write_bytes, atomic_write_json
from jobs.sensing.features import hold, schedule_features


@dataclass(frozen=True)
class Dataset:
    states: np.ndarray   # (N, T+1, D) float32, padding repeats the last valid state
    actions: np.ndarray  # (N, T, A) float32, actions[t] drives s_t -> s_{t+1}
    lengths: np.ndarray  # (N,) int64, transitions per episode
    periods: np.ndarray  # (D,) int64 nominal refresh period per channel
    tiers: tuple[str, ...]  # (D,) tier name per channel
    refresh: np.ndarray  # (N, T+1+E, D) bool
    meta: dict = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[1])

    @property
    def n_channels(self) -> int:
        return int(self.states.shape[2])

    @property
    def n_actions(self) -> int:
        return int(self.actions.shape[2])

    def features(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """held (N, T+1, D), staleness/P and ttr/P (N, T+1, D), all float32."""
        tau, stale, ttr = schedule_features(self.refresh, self.periods, self.states.shape[1])
        return hold(self.states, tau), stale, ttr

    def with_refresh(self, refresh: np.ndarray, **meta) -> Dataset:
        """The same episodes seen through another schedule (an asynchronous view)."""
        return Dataset(self.states, self.actions, self.lengths, self.periods, self.tiers, refresh, {**self.meta, **meta})

    def save(self, directory: Path) -> None:
        """Write `arrays.safetensors`, then `meta.json`, the commit marker carrying the arrays' size and sha256."""
        from safetensors.numpy import save

        arrays = {
            "states": self.states, "actions": self.actions, "lengths": self.lengths,
            "periods": self.periods, "refresh": self.refresh.astype(np.uint8),
        }
        data = save({k: np.ascontiguousarray(v) for k, v in arrays.items()})
        atomic_write_bytes(Path(directory) / "arrays.safetensors", data)
        atomic_write_json(Path(directory) / "meta.json", {
            "tiers": list(self.tiers), "meta": self.meta,
            "arrays": {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}})

    @staticmethod
    def load(directory: Path) -> Dataset:
        """The dataset `save` committed; refuses arrays that are not the ones `meta.json` names."""
        from safetensors.numpy import load_file

        m = json.loads((Path(directory) / "meta.json").read_text())
        arrays_path = Path(directory) / "arrays.safetensors"
        a = load_file(str(arrays_path))
        if "arrays" in m and arrays_path.stat().st_size != m["arrays"]["bytes"]:  # older datasets carry no size
            raise ValueError(f"{arrays_path} is not the file {directory}/meta.json commits (size differs)")
        return Dataset(a["states"], a["actions"], a["lengths"], a["periods"], tuple(m["tiers"]),
                       a["refresh"].astype(bool), m["meta"])


SPLIT_FRACTIONS = (0.8, 0.1, 0.1)


def split_episodes(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """80/10/10 split by episode, fixed per dataset (depends on n and a dataset-level seed only)."""
    if n < 3:
        raise ValueError(f"need at least 3 episodes to split train/val/test, got {n}")
    perm = seeds.rng(seed, n, seeds.SPLIT).permutation(n)
    n_val = max(1, round(SPLIT_FRACTIONS[1] * n))
    n_test = max(1, round(SPLIT_FRACTIONS[2] * n))
    n_train = n - n_val - n_test
    return {"train": np.sort(perm[:n_train]), "val": np.sort(perm[n_train:n_train + n_val]),
            "test": np.sort(perm[n_train + n_val:])}


@dataclass(frozen=True)
class Norm:
    mean: np.ndarray  # (D,)
    std: np.ndarray   # (D,)

    @staticmethod
    def fit(ds: Dataset, episodes: np.ndarray) -> Norm:
        """Channel statistics of the valid full-rate states of the given (training) episodes."""
        rows = [ds.states[e, : ds.lengths[e] + 1] for e in episodes]
        x = np.concatenate(rows, axis=0).astype(np.float64)
        std = x.std(axis=0)
        return Norm(x.mean(axis=0).astype(np.float32), np.where(std < 1e-6, 1.0, std).astype(np.float32))

    def apply(self, x):
        return (x - self.mean) / self.std

    def invert(self, x):
        return x * self.std + self.mean

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @staticmethod
    def from_json(d: dict) -> Norm:
        return Norm(np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32))


def valid_mask(ds: Dataset) -> np.ndarray:
    """(N, T) bool: transition t of episode n exists."""
    return np.arange(ds.n_steps)[None, :] < ds.lengths[:, None]
