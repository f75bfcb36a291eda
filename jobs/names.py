"""The project's vocabulary: every enumerated name a cell, row or stage can carry.

One tuple per kind, in the order reports show them. Everything else (config validation, the
planner, the query filters, the tables) imports these instead of spelling them again.
"""

from __future__ import annotations

RUNGS: tuple[str, ...] = ("A-ZOH", "F-blind", "F")               # the model ladder, weakest first
ENVS: tuple[str, ...] = ("Ant-v4", "HalfCheetah-v4", "Walker2d-v4")
ACT3_WORLDS: tuple[str, ...] = ("reveal", "causal")               # Act 3 latched-actuator worlds
LATCHED = "latched"                                               # Act 1's positive control (a latched MuJoCo env)
WORLDS: tuple[str, ...] = (*ACT3_WORLDS, LATCHED)                 # every value of the cell field `world`
SCHEDULES: tuple[str, ...] = ("periodic", "jitter10", "jitter50")
PROBE_SCHEDULES: tuple[str, ...] = ("periodic", "jitter50")      # the schedules the Act 3 probe supports
PROTOCOLS: tuple[str, ...] = ("cutoff", "sensor_faithful")        # rollout protocols
TIERS: tuple[str, ...] = ("fast", "medium", "slow")
ARMS: tuple[str, ...] = ("aligned", "teacher_forced", "aligned_cutoff")   # fine-tuning arms
CONTEXT_MODES: tuple[str, ...] = ("sliding", "growing", "recompute")   # Act 2 planner context handling
VELOCITY_MODES: tuple[str, ...] = ("mean", "next")                    # Act 2 forward-velocity reading
PRECISIONS: tuple[str, ...] = ("bf16", "fp32")                         # world-model computing precision
PRECISION_SETTINGS: tuple[str, ...] = ("auto", *PRECISIONS)            # a profile's choice; "auto": by the hardware
STUDIES: tuple[str, ...] = ("act1", "act2", "act3", "finetune")
STAGES: tuple[str, ...] = ("train_policy", "collect", "toy_data", "train", "evaluate", "probe", "finetune",
                           "control", "reference_control")
CELL_FIELDS: tuple[str, ...] = ("env", "world", "schedule", "rung", "seed", "eval_seed", "arm")
INT_CELL_FIELDS: frozenset[str] = frozenset({"seed", "eval_seed"})

# values each string cell field may take (integers are open-ended)
CELL_VALUES: dict[str, tuple[str, ...]] = {"env": ENVS, "world": WORLDS, "schedule": SCHEDULES, "rung": RUNGS,
                                           "arm": ARMS}


def check(kind: str, value: str, allowed: tuple[str, ...]) -> str:
    """`value` if it is one of `allowed`, else ValueError naming the allowed values."""
    if value not in allowed:
        raise ValueError(f"unknown {kind} {value!r}; allowed: {', '.join(allowed)}")
    return value
