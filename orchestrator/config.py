"""Profiles: load, override with --set, validate before any job starts.

A profile is a YAML tree (configs/<name>.yaml). `--set a.b=value` may only change a field that
exists; values are parsed as YAML. Validation names the offending field and the allowed values.
"""

from __future__ import annotations

import copy
import hashlib
import json
from typing import Any

import yaml

from configs import CONFIG_DIR, PROFILES
from jobs.envs.latched import WORLDS
from jobs.envs.mujoco import ENVS
from jobs.finetune import ARMS
from jobs.probe import PROBE_SCHEDULES
from jobs.sensing.rungs import RUNGS
from jobs.sensing.schedules import SCHEDULES


class ConfigError(ValueError):
    """A bad profile, override or CLI value; raised before any job starts."""


def load_profile(name: str, sets: list[str] | None = None) -> dict:
    if name not in PROFILES:
        raise ConfigError(f"unknown profile {name!r}; allowed: {', '.join(PROFILES)}")
    cfg = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())
    for item in sets or []:
        apply_set(cfg, item)
    validate(cfg)
    return cfg


def apply_set(cfg: dict, item: str) -> None:
    if "=" not in item:
        raise ConfigError(f"--set expects key=value, got {item!r}")
    path, raw = item.split("=", 1)
    parts = path.strip().split(".")
    node = cfg
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[:i]) or "<top level>"
            allowed = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a section)"
            raise ConfigError(f"unknown --set field {path!r}: {part!r} is not in {where}; allowed: {allowed}")
        if i == len(parts) - 1:
            old = node[part]
            if isinstance(old, dict):
                raise ConfigError(f"--set {path!r} names a section; allowed fields: {', '.join(sorted(old))}")
            node[part] = _parse_value(raw)
        else:
            node = node[part]


def _parse_value(raw: str) -> Any:
    """YAML value, with YAML 1.1's gap filled: '1e30' and '3e-4' are numbers, not strings."""
    v = yaml.safe_load(raw)
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


def _positive(cfg: dict, path: str, kind: type = int, allow_zero: bool = False) -> None:
    v: Any = cfg
    for p in path.split("."):
        v = v[p]
    ok_type = isinstance(v, (int, float)) and not isinstance(v, bool) if kind is float else isinstance(v, int) and not isinstance(v, bool)
    if not ok_type or (v < 0 if allow_zero else v <= 0):
        need = "a non-negative" if allow_zero else "a positive"
        raise ConfigError(f"{path} must be {need} {'number' if kind is float else 'integer'}, got {v!r}")


def _choice(cfg: dict, path: str, allowed: tuple[str, ...], many: bool = False) -> None:
    v: Any = cfg
    for p in path.split("."):
        v = v[p]
    vals = v if many else [v]
    if many and (not isinstance(v, list) or not v):
        raise ConfigError(f"{path} must be a non-empty list; allowed values: {', '.join(allowed)}")
    for x in vals:
        if x not in allowed:
            raise ConfigError(f"{path}: unknown value {x!r}; allowed: {', '.join(allowed)}")
    if many and len(set(vals)) != len(vals):
        raise ConfigError(f"{path} has duplicates: {vals}")


def validate(cfg: dict) -> None:
    """Check every field of the profile tree (see configs/paper.yaml for the reference tree)."""
    ref = yaml.safe_load((CONFIG_DIR / "paper.yaml").read_text())
    _same_tree(ref, cfg, "")
    _choice(cfg, "precision", ("bf16", "fp32"))
    _choice(cfg, "device", ("auto", "cpu", "cuda"))
    _choice(cfg, "rungs", RUNGS, many=True)
    _choice(cfg, "act3.worlds", WORLDS, many=True)
    _choice(cfg, "act1.envs", ENVS, many=True)
    _choice(cfg, "act1.schedules", SCHEDULES, many=True)
    _choice(cfg, "finetune.schedules", SCHEDULES, many=True)
    _choice(cfg, "finetune.arms", ARMS, many=True)
    _positive(cfg, "finetune.epochs")
    _positive(cfg, "finetune.rollout_batch")
    _positive(cfg, "finetune.lr", float)
    _positive(cfg, "finetune.steps_per_epoch", allow_zero=True)
    for flag in ("deterministic", "terminate_when_unhealthy"):
        if not isinstance(cfg["act1"]["collect"][flag], bool):
            raise ConfigError(f"act1.collect.{flag} must be true or false")
    _choice(cfg, "act3.schedules", PROBE_SCHEDULES, many=True)
    _validate_act2(cfg)
    if not isinstance(cfg["seeds"], list) or not cfg["seeds"] or any(not isinstance(s, int) or s < 0 for s in cfg["seeds"]):
        raise ConfigError(f"seeds must be a non-empty list of non-negative integers, got {cfg['seeds']!r}")
    for p in ("model.d_model", "model.n_layer", "model.n_head", "model.context", "train.batch_size",
              "train.epochs", "eval.horizon", "eval.stride", "act3.toy.episodes", "act3.toy.steps",
              "act3.toy.m", "act3.probe.pairs", "act1.policy.steps", "act1.policy.checkpoint_every",
              "act1.policy.eval_every", "act1.policy.eval_episodes", "act1.collect.episodes", "act1.collect.max_steps",
              "act1.model.d_model", "act1.model.n_layer", "act1.model.n_head", "act1.train.epochs"):
        _positive(cfg, p)
    for p in ("train.lr", "train.grad_clip", "act3.toy.dt"):
        _positive(cfg, p, float)
    for p in ("train.weight_decay",):
        _positive(cfg, p, float, allow_zero=True)
    _positive(cfg, "act3.probe.probe_seed", allow_zero=True)
    _positive(cfg, "act1.policy.seed", allow_zero=True)
    _positive(cfg, "act1.collect.seed", allow_zero=True)
    if cfg["act1"]["model"]["d_model"] % cfg["act1"]["model"]["n_head"]:
        raise ConfigError("act1.model.d_model must be divisible by act1.model.n_head")
    if cfg["act1"]["collect"]["episodes"] < 10:
        raise ConfigError(f"act1.collect.episodes must be >= 10 (80/10/10 split), got {cfg['act1']['collect']['episodes']}")
    need = cfg["model"]["context"] + cfg["eval"]["horizon"]
    if cfg["act1"]["collect"]["max_steps"] < need:
        raise ConfigError(f"act1.collect.max_steps must be >= context + eval.horizon = {need}")
    _positive(cfg, "ray.num_cpus", allow_zero=True)
    _positive(cfg, "ray.max_retries", allow_zero=True)
    if cfg["model"]["d_model"] % cfg["model"]["n_head"]:
        raise ConfigError("model.d_model must be divisible by model.n_head")
    if cfg["act3"]["toy"]["steps"] < 87:
        raise ConfigError(f"act3.toy.steps must be >= 87 (the probe uses steps 5..86), got {cfg['act3']['toy']['steps']}")
    if cfg["act3"]["toy"]["episodes"] < 10:
        raise ConfigError(f"act3.toy.episodes must be >= 10 (80/10/10 split), got {cfg['act3']['toy']['episodes']}")
    if cfg["model"]["context"] != 32:
        raise ConfigError("model.context must be 32 (rollouts and the probe use 32 context steps)")
    for stage, res in cfg["resources"].items():
        _positive(cfg, f"resources.{stage}.num_cpus", float, allow_zero=True)
        _positive(cfg, f"resources.{stage}.num_gpus", float, allow_zero=True)
        if res["num_cpus"] == 0 and res["num_gpus"] == 0:
            raise ConfigError(f"resources.{stage} requests nothing; give num_cpus or num_gpus > 0")


def _validate_act2(cfg: dict) -> None:
    from jobs.envs.rewards import VELOCITY_MODES
    from jobs.planning.dynamics import CONTEXT_MODES

    _choice(cfg, "act2.envs", ENVS, many=True)
    _choice(cfg, "act2.schedules", SCHEDULES, many=True)
    _choice(cfg, "act2.context_mode", CONTEXT_MODES)
    _choice(cfg, "act2.velocity", VELOCITY_MODES)
    for p in ("act2.reference_seeds", "act2.episodes", "act2.max_steps", "act2.cem.candidates", "act2.cem.elites",
              "act2.cem.iterations"):
        _positive(cfg, p)
    _positive(cfg, "act2.cem.beta", float)
    for env in ENVS:
        _positive(cfg, f"act2.eval_seeds.{env}")
        _positive(cfg, f"act2.horizon.{env}")
    a2 = cfg["act2"]
    if a2["cem"]["elites"] > a2["cem"]["candidates"]:
        raise ConfigError(f"act2.cem.elites ({a2['cem']['elites']}) must be <= act2.cem.candidates "
                          f"({a2['cem']['candidates']})")
    if not isinstance(a2["terminate_when_unhealthy"], bool):
        raise ConfigError("act2.terminate_when_unhealthy must be true or false")
    if a2["context_mode"] == "growing":
        for env in ENVS:
            if a2["horizon"][env] > cfg["model"]["context"]:
                raise ConfigError(f"act2.horizon.{env} must be <= model.context with context_mode growing")


def _same_tree(ref: dict, cfg: dict, where: str) -> None:
    for k in cfg:
        if k not in ref:
            raise ConfigError(f"unknown field {where + k!r}; allowed: {', '.join(sorted(ref))}")
    for k, v in ref.items():
        if k not in cfg:
            raise ConfigError(f"missing field {where + k!r}")
        if isinstance(v, dict):
            if not isinstance(cfg[k], dict):
                raise ConfigError(f"{where + k} must be a section with fields {', '.join(sorted(v))}")
            _same_tree(v, cfg[k], f"{where}{k}.")


def config_hash(cfg: dict) -> str:
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]


def section(cfg: dict, *path: str) -> dict:
    node = cfg
    for p in path:
        node = node[p]
    return copy.deepcopy(node)
