"""Random streams: every generator the project uses is derived here from named tags.

A stream is a `numpy.random.SeedSequence` over integers `[owner seed, TAG, ...]`. Changing a tag's
value changes every number downstream (and the tags are part of the results' meaning), so they are
fixed constants, never reused.

Streams are not all disjoint. `SeedSequence` pads entropy shorter than four words with zeros, so
`[a, b]`, `[a, b, 0]` and `[a, b, 0, 0]` are one stream, and the two untagged streams below
(`train_windows`, `probe_pair`: `[seed, epoch]`, `[probe seed, k]`) meet tagged ones, e.g.
`train_windows(s, 5)` is `[s, CONTROL_CEM, 0]` and `train_windows(s, 1)` is `[s, POLICY_TRAIN, 0]`.
Where they meet they feed draws of different kinds in different jobs (a training epoch's window
permutation; a control episode's CEM noise, or SAC's reseed); no statistic compares the two, so
the overlap biases no result. Tagging those two streams now would change every trained model, so
it is left as it is.
"""

from __future__ import annotations

import numpy as np

from jobs.names import ACT3_WORLDS, SCHEDULES

# Schedule realizations: [seed, tag, schedule index]; Act 3 adds the world index to its tag.
ACT1_SCHEDULE = 0            # Act 1 dataset views (seed = the training seed)
ACT3_SCHEDULE = 1            # Act 3 toy datasets: tag 1 + world index (1 = reveal, 2 = causal)
CONTROL_SCHEDULE = 3         # Act 2 control episodes (seed = the evaluation seed)
CONTROL_RESET = 4            # Act 2 env resets, shared by control and reference control
CONTROL_CEM = 5              # Act 2 CEM sampling noise
TOY_DYNAMICS = 7             # Act 3 commands and initial states: [*schedule entropy, 7]
FINETUNE_BATCHES = 7101      # fine-tuning batch passes: [seed, 7101, pass]
SPLIT = 8010                 # the 80/10/10 episode split: [seed, n_episodes, 8010]
POLICY_TRAIN = 1             # SAC: [seed, 1, timesteps done] reseeds a (resumed) learner
POLICY_EVAL = 2              # SAC evaluation env and episodes: [seed, 2, (episode)]


def stream(*entropy: int) -> np.random.SeedSequence:
    """The SeedSequence of a stream given as integers."""
    return np.random.SeedSequence([int(e) for e in entropy])


def rng(*entropy: int) -> np.random.Generator:
    """A numpy Generator on the stream `entropy`."""
    return np.random.default_rng(stream(*entropy))


def seed_int(*entropy: int) -> int:
    """A 32-bit integer seed on the stream `entropy` (for env.reset, torch generators, SB3)."""
    return int(stream(*entropy).generate_state(1)[0])


def act1_schedule(seed: int, schedule: str) -> list[int]:
    """Schedule entropy of an Act 1 dataset view."""
    return [int(seed), ACT1_SCHEDULE, SCHEDULES.index(schedule)]


def act3_schedule(seed: int, world: str, schedule: str) -> list[int]:
    """Schedule entropy of an Act 3 toy dataset: each (world, schedule, seed) its own."""
    return [int(seed), ACT3_SCHEDULE + ACT3_WORLDS.index(world), SCHEDULES.index(schedule)]


def control_schedule(eval_seed: int, schedule: str) -> list[int]:
    """Schedule entropy of an Act 2 control job (the evaluation seed's own realization)."""
    return [int(eval_seed), CONTROL_SCHEDULE, SCHEDULES.index(schedule)]


# Streams older than the tags, kept as they are (changing their entropy changes results).
PROBE_SCHEDULE = 99          # Act 3 probe pairs' schedules: [probe seed, 99] (+ pair index)


def train_windows(seed: int, epoch: int) -> list[int]:
    """Entropy of a training epoch's window offsets and order: [seed, epoch] (untagged)."""
    return [int(seed), int(epoch)]


def probe_pair(probe_seed: int, k: int) -> list[int]:
    """Entropy of probe pair k's commands, initial state and gate draws: [probe seed, k] (untagged)."""
    return [int(probe_seed), int(k)]


def probe_schedule(probe_seed: int) -> list[int]:
    """Schedule entropy of the probe pairs (episode_refresh_mask adds the pair index)."""
    return [int(probe_seed), PROBE_SCHEDULE]
