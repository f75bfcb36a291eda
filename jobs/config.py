"""The profile as one typed tree: frozen pydantic models, validated once when a profile loads.

`Profile` mirrors `configs/paper.yaml` field for field (the one place paper values live; the
models hold types and bounds, no defaults). Every number is finite and bounded, every name is one
of `jobs.names`; stages receive these section objects. Imports no torch or MuJoCo.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

from jobs.names import (
    ACT3_WORLDS,
    ARMS,
    CONTEXT_MODES,
    ENVS,
    PRECISION_SETTINGS,
    PROBE_SCHEDULES,
    RUNGS,
    SCHEDULES,
    VELOCITY_MODES,
    WORLDS,
)

# Upper bounds: far above the paper's budgets, low enough that a typo cannot exhaust the machine.
MAX_SEEDS = 100
MAX_COUNT = 1_000_000          # episodes, probe pairs
MAX_STEPS = 100_000_000        # SAC steps
MAX_EPISODE_STEPS = 100_000
MAX_EVAL_SEEDS = 1_000
MAX_CANDIDATES = 65_536
MAX_WIDTH = 8_192              # d_model, batch sizes
MAX_DEPTH = 256                # layers, heads, iterations, epochs per 100
MAX_CPUS = 1_024.0
MAX_GPUS = 64.0
MIN_SHARE = 0.01               # a fractional resource below this floods the scheduler

PosInt = Annotated[int, Field(gt=0, le=MAX_COUNT)]
NonNegInt = Annotated[int, Field(ge=0, le=2**31 - 1)]
PosFloat = Annotated[float, Field(gt=0.0)]             # finite (no inf, no nan), no upper bound
NonNegFloat = Annotated[float, Field(ge=0.0)]
Width = Annotated[int, Field(gt=0, le=MAX_WIDTH)]
Depth = Annotated[int, Field(gt=0, le=MAX_DEPTH)]
Epochs = Annotated[int, Field(gt=0, le=10_000)]
EpisodeSteps = Annotated[int, Field(gt=0, le=MAX_EPISODE_STEPS)]

Rung = Literal[RUNGS]  # type: ignore[valid-type]
Env = Literal[ENVS]  # type: ignore[valid-type]
World = Literal[WORLDS]  # type: ignore[valid-type]
Act3World = Literal[ACT3_WORLDS]  # type: ignore[valid-type]
Schedule = Literal[SCHEDULES]  # type: ignore[valid-type]
ProbeSchedule = Literal[PROBE_SCHEDULES]  # type: ignore[valid-type]
Arm = Literal[ARMS]  # type: ignore[valid-type]


def choices(item, max_len: int = 16):
    """A non-empty list of distinct names."""
    return Annotated[list[item], Field(min_length=1, max_length=max_len)]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    @model_validator(mode="after")
    def _distinct(self):
        for name, value in self:
            if isinstance(value, list) and len(set(map(str, value))) != len(value):
                raise ValueError(f"{name} has duplicates: {value}")
        return self


class ModelOverride(Section):
    d_model: Width
    n_layer: Depth
    n_head: Depth

    @model_validator(mode="after")
    def _heads(self):
        if self.d_model % self.n_head:
            raise ValueError("d_model must be divisible by n_head")
        return self


class ModelSpec(ModelOverride):
    context: Literal[32]       # rollouts and the probe use 32 context steps


class TrainSpec(Section):
    lr: PosFloat
    weight_decay: NonNegFloat
    grad_clip: PosFloat
    batch_size: Width
    epochs: Epochs


class EpochsOverride(Section):
    epochs: Epochs


class EvalSpec(Section):
    horizon: Annotated[int, Field(gt=0, le=1_000)]
    stride: Annotated[int, Field(gt=0, le=MAX_EPISODE_STEPS)]


class PolicySpec(Section):
    steps: Annotated[int, Field(gt=0, le=MAX_STEPS)]
    checkpoint_every: Annotated[int, Field(gt=0, le=MAX_STEPS)]
    eval_every: Annotated[int, Field(gt=0, le=MAX_STEPS)]
    eval_episodes: Annotated[int, Field(gt=0, le=1_000)]
    seed: NonNegInt


class CollectSpec(Section):
    episodes: Annotated[int, Field(ge=10, le=MAX_COUNT)]      # 80/10/10 split
    max_steps: EpisodeSteps
    deterministic: bool
    seed: NonNegInt
    terminate_when_unhealthy: bool


class LatchedSpec(Section):
    """Act 1's positive control: `env` collected with its own SAC policy, each action reaching the
    actuators only when observation channel `gate_channel` refreshes (held in between)."""

    env: Env
    schedules: choices(Schedule)
    gate_channel: Annotated[int, Field(ge=0, le=1_000)]

    @model_validator(mode="after")
    def _gate(self):
        from jobs.envs.spaces import OBS_DIM, channel_tier  # no MuJoCo import: sizes and tiers only

        if self.gate_channel >= OBS_DIM[self.env]:
            raise ValueError(f"act1.latched.gate_channel must be < {OBS_DIM[self.env]} (the obs size of {self.env})")
        if channel_tier(self.env, self.gate_channel) == "fast":
            raise ValueError(f"act1.latched.gate_channel {self.gate_channel} of {self.env} is a fast channel "
                             "(it refreshes every step, so nothing would be latched); choose a medium or slow one")
        return self


class Act1Spec(Section):
    envs: choices(Env)
    schedules: choices(Schedule)
    policy: PolicySpec
    collect: CollectSpec
    model: ModelOverride
    train: EpochsOverride
    latched: LatchedSpec | None       # null: no positive control (its verdicts then stay undecided)


class CEMSpec(Section):
    candidates: Annotated[int, Field(gt=0, le=MAX_CANDIDATES)]
    elites: Annotated[int, Field(gt=0, le=MAX_CANDIDATES)]
    iterations: Depth
    beta: PosFloat

    @model_validator(mode="after")
    def _elites(self):
        if self.elites > self.candidates:
            raise ValueError(f"act2.cem.elites ({self.elites}) must be <= act2.cem.candidates ({self.candidates})")
        return self


PerEnvSeeds = dict[Env, Annotated[int, Field(gt=0, le=MAX_EVAL_SEEDS)]]
PerEnvHorizon = dict[Env, Annotated[int, Field(gt=0, le=1_000)]]


class Act2Spec(Section):
    envs: choices(Env)
    schedules: choices(Schedule)
    eval_seeds: PerEnvSeeds
    reference_seeds: Annotated[int, Field(gt=0, le=MAX_EVAL_SEEDS)]
    episodes: Annotated[int, Field(gt=0, le=1_000)]
    max_steps: EpisodeSteps
    cem: CEMSpec
    horizon: PerEnvHorizon
    context_mode: Literal[CONTEXT_MODES]  # type: ignore[valid-type]
    velocity: Literal[VELOCITY_MODES]  # type: ignore[valid-type]
    terminate_when_unhealthy: bool

    @model_validator(mode="after")
    def _every_env(self):
        for field in ("eval_seeds", "horizon"):
            missing = [e for e in ENVS if e not in getattr(self, field)]
            if missing:
                raise ValueError(f"act2.{field} needs every env; missing: {', '.join(missing)}")
        return self


class FinetuneSpec(Section):
    schedules: choices(Schedule)
    arms: choices(Arm)
    epochs: Epochs
    lr: PosFloat
    rollout_batch: Width
    steps_per_epoch: Annotated[int, Field(gt=0, le=MAX_COUNT)] | None   # null: one teacher-forced epoch of windows


class ToySpec(Section):
    episodes: Annotated[int, Field(ge=10, le=MAX_COUNT)]      # 80/10/10 split
    steps: Annotated[int, Field(ge=87, le=MAX_EPISODE_STEPS)]  # the probe uses steps 5..86
    m: Annotated[int, Field(gt=0, le=64)]
    alpha: Annotated[float, Field(gt=0.0, le=1.0)]             # velocity decay
    dt: PosFloat


class ProbeSpec(Section):
    pairs: PosInt
    probe_seed: NonNegInt


class Act3Spec(Section):
    worlds: choices(Act3World)
    schedules: choices(ProbeSchedule)
    toy: ToySpec
    probe: ProbeSpec


class VerdictSpec(Section):
    """The bounds the report's verdicts test against (analysis.verdicts); bounds are printed beside each verdict."""

    alpha: Annotated[float, Field(gt=0.0, le=0.25)]            # level of every one-sided test (TOST: 1 - 2 alpha)
    act3_bound_frac: Annotated[float, Field(gt=0.0, le=1.0)]   # Act 3 bound: this fraction of the causal target
    act1_bound: Annotated[float, Field(gt=0.0, le=1.0)]        # Act 1 / fine-tuning bound on slow-tier ZOH skill
    act2_bound_frac: Annotated[float, Field(gt=0.0, le=1.0)]   # Act 2 bound: this fraction of the reference return
    # Act 2's instrument check: an env is judged only where the learned planner's return (F-blind and F, each) is
    # shown above this fraction of the simulator reference planner's mean (one-sided t over evaluation seeds)
    act2_planner_frac: Annotated[float, Field(gt=0.0, le=1.0)]
    # Act 3's sensitivity check (sensor_faithful / causal / periodic, off P4's cell): every rung's peak separation
    # within target +- this fraction of the target, by TOST (two-sided: an overshoot fails too)
    act3_check_frac: Annotated[float, Field(gt=0.0, le=1.0)]
    # fine-tuning gate: TOST bound on the gate (arm - teacher_forced, slow-tier ZOH skill); below the paper's gate
    # effect (about +0.004), so a gate of the paper's size cannot be called "equivalent to 0"
    finetune_gate_bound: Annotated[float, Field(gt=0.0, le=1.0)]


class Resources(Section):
    num_cpus: Annotated[int | float, Field(ge=0, le=MAX_CPUS)]     # ints stay ints (as written in the profile)
    num_gpus: Annotated[int | float, Field(ge=0, le=MAX_GPUS)]

    @model_validator(mode="after")
    def _something(self):
        if self.num_cpus == 0 and self.num_gpus == 0:
            raise ValueError("requests nothing; give num_cpus or num_gpus > 0")
        for name, v in (("num_cpus", self.num_cpus), ("num_gpus", self.num_gpus)):
            if 0 < v < MIN_SHARE:
                raise ValueError(f"{name} must be 0 or >= {MIN_SHARE}, got {v}")
        return self


class StageResources(Section):
    toy_data: Resources
    train: Resources
    probe: Resources
    train_policy: Resources
    collect: Resources
    finetune: Resources
    evaluate: Resources
    control: Resources
    reference_control: Resources


class RaySpec(Section):
    num_cpus: Annotated[int, Field(ge=0, le=int(MAX_CPUS))]     # 0: every core of a local cluster
    max_retries: Annotated[int, Field(ge=0, le=100)]


class Profile(Section):
    name: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    precision: Literal[PRECISION_SETTINGS]  # type: ignore[valid-type]
    device: Literal["auto", "cpu", "cuda"]
    max_jobs: Annotated[int, Field(gt=0, le=10_000_000)]
    seeds: Annotated[list[NonNegInt], Field(min_length=1, max_length=MAX_SEEDS)]
    rungs: choices(Rung)
    model: ModelSpec
    train: TrainSpec
    eval: EvalSpec
    act1: Act1Spec
    act2: Act2Spec
    finetune: FinetuneSpec
    act3: Act3Spec
    verdicts: VerdictSpec
    resources: StageResources
    ray: RaySpec

    @model_validator(mode="after")
    def _cross(self):
        need = self.model.context + self.eval.horizon
        if self.act1.collect.max_steps < need:
            raise ValueError(f"act1.collect.max_steps must be >= context + eval.horizon = {need}")
        if self.act2.context_mode == "growing":
            for env in ENVS:
                if self.act2.horizon[env] > self.model.context:
                    raise ValueError(f"act2.horizon.{env} must be <= model.context with context_mode growing")
        return self


# ---- what one job computes from: the slice of the profile its key hashes, as typed objects ----

class Cell(Section):
    env: Env | None = None
    world: World | None = None
    schedule: Schedule | None = None
    rung: Rung | None = None
    seed: NonNegInt | None = None
    eval_seed: NonNegInt | None = None
    arm: Arm | None = None


class JobSpec(Section):
    cell: Cell


class PolicyJob(JobSpec):
    policy: PolicySpec


class LatchJob(Section):
    gate_channel: Annotated[int, Field(ge=0, le=1_000)]


class CollectJob(JobSpec):
    collect: CollectSpec
    latch: LatchJob | None = None     # the latched control's collections only (cell world = latched)


class ToyDataJob(JobSpec):
    toy: ToySpec


class TrainJob(JobSpec):
    model: ModelSpec                  # Act 1 jobs carry the profile's model with Act 1's overrides
    train: TrainSpec
    precision: Literal[PRECISION_SETTINGS]  # type: ignore[valid-type]


class EvaluateJob(JobSpec):
    eval: EvalSpec
    precision: Literal[PRECISION_SETTINGS]  # type: ignore[valid-type]


class ProbeJob(JobSpec):
    probe: ProbeSpec
    toy: ToySpec
    precision: Literal[PRECISION_SETTINGS]  # type: ignore[valid-type]
    construction: Literal["shared_history"]   # the paired worlds' construction (jobs.probe.CONSTRUCTION)


class FinetuneRun(Section):
    epochs: Epochs
    lr: PosFloat
    rollout_batch: Width
    steps_per_epoch: Annotated[int, Field(gt=0, le=MAX_COUNT)] | None


class FinetuneJob(JobSpec):
    finetune: FinetuneRun
    train: TrainSpec
    precision: Literal[PRECISION_SETTINGS]  # type: ignore[valid-type]


class CEMRun(CEMSpec):
    horizon: Annotated[int, Field(gt=0, le=1_000)]     # the env's horizon, resolved by the planner


class ControlRun(Section):
    cem: CEMRun
    episodes: Annotated[int, Field(gt=0, le=1_000)]
    max_steps: EpisodeSteps
    velocity: Literal[VELOCITY_MODES]  # type: ignore[valid-type]
    terminate_when_unhealthy: bool
    context_mode: Literal[CONTEXT_MODES] | None = None  # type: ignore[valid-type]  # None: the simulator planner


class ControlJob(JobSpec):
    control: ControlRun
    precision: Literal[PRECISION_SETTINGS] = "fp32"  # type: ignore[valid-type]  # the simulator planner has none


JOB_SPECS: dict[str, type[JobSpec]] = {
    "train_policy": PolicyJob, "collect": CollectJob, "toy_data": ToyDataJob, "train": TrainJob,
    "evaluate": EvaluateJob, "probe": ProbeJob, "finetune": FinetuneJob, "control": ControlJob,
    "reference_control": ControlJob,
}
