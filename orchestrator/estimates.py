"""Shipped per-stage job times: the first run's ETA, before the run has timed a stage itself.

``configs/estimates/walls.yaml`` holds, per profile and CPU kind, the mean wall of one job per
(study, stage) as measured by a whole run of that profile on that kind (where the numbers come
from is written beside them). The CPU kind is read from /proc/cpuinfo's flags, as
`precision: auto` reads them (:func:`cpu_kind`): ``amx`` (AMX-BF16), ``avx512_bf16``
(AVX512-BF16 without AMX), ``avx512`` (AVX-512 without bf16 instructions, or oneDNN capped at
AVX512_CORE, the stand-in measured for it), else ``other``. A kind the profile was never
measured on borrows the nearest measured kind's numbers and says so; a profile never measured
has none (its stages are timed by the run).
"""

from __future__ import annotations

import os
import re
from functools import cache
from pathlib import Path

from configs import CONFIG_DIR

WALLS = CONFIG_DIR / "estimates" / "walls.yaml"
KINDS = ("amx", "avx512_bf16", "avx512", "other")
#: where a kind's own numbers are missing, the kinds tried instead, nearest first
NEAREST = {"amx": ("avx512_bf16", "avx512"), "avx512_bf16": ("amx", "avx512"), "avx512": ("avx512_bf16", "amx"),
           "other": ("avx512", "avx512_bf16", "amx")}


def cpu_kind(cpuinfo: str | None = None, env: dict | None = None) -> str:
    """``amx``, ``avx512_bf16``, ``avx512`` or ``other`` from /proc/cpuinfo's flags (and oneDNN's ISA cap)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            cpuinfo = ""
    match = re.search(r"^(?:flags|Features)\s*:\s*(.+)$", cpuinfo, re.M)
    flags = set(match.group(1).split()) if match else set()
    env = os.environ if env is None else env
    cap = (env.get("ONEDNN_MAX_CPU_ISA") or env.get("DNNL_MAX_CPU_ISA") or "").strip().upper()
    if cap.startswith("AVX512_CORE") and cap not in ("AVX512_CORE_BF16", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16"):
        return "avx512" if "avx512f" in flags else "other"   # the cap hides AMX and AVX512-BF16 from oneDNN
    if "amx_bf16" in flags and cap in ("", "DEFAULT", "ALL", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16"):
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    return "avx512" if "avx512f" in flags else "other"


@cache
def _table() -> dict:
    import yaml
    try:
        return yaml.safe_load(WALLS.read_text(encoding="utf-8")) or {}
    except (OSError, yaml.YAMLError):
        return {}


def estimates(profile: str, kind: str | None = None) -> tuple[dict[tuple[str, str], float], str]:
    """({(study, stage): seconds per job}, a few words on where they come from) for `profile` on `kind`
    (default this machine's); ({}, why) where the profile was never measured."""
    kind = kind or cpu_kind()
    measured = {k: v for k, v in (_table().get(profile) or {}).items() if isinstance(v, dict) and v.get("stages")}
    if not measured:
        return {}, f"no job times shipped for profile {profile}"
    used = kind if kind in measured else next((k for k in NEAREST.get(kind, KINDS) if k in measured), None)
    if used is None:
        used = next(iter(measured))
    walls = {}
    for name, seconds in measured[used]["stages"].items():
        study, _, stage = str(name).partition("/")
        if stage and isinstance(seconds, int | float) and seconds > 0:
            walls[(study, stage)] = float(seconds)
    said = f"job times shipped for {profile} on {used}" + ("" if used == kind else f" (none measured on {kind})")
    return walls, said
