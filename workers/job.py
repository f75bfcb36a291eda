"""A job: one stage applied to one resolved spec, addressed by the hash of what it computes from.

The key hashes the stage, the resolved spec and the keys of its inputs, so the same inputs give
the same key (done once) and any upstream change re-keys everything downstream. Each input is a
`Dep` naming the input job's stage and key, so a stage finds its inputs without guessing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import NamedTuple

from jobs.names import CELL_FIELDS


class Dep(NamedTuple):
    stage: str
    key: str


@dataclass(frozen=True)
class Job:
    key: str
    study: str
    stage: str
    cell: dict            # a subset of CELL_FIELDS
    spec: dict            # the resolved spec the stage computes from (includes the cell)
    deps: dict            # role -> Dep(stage, key) of an input job
    resources: dict       # num_cpus, num_gpus

    @property
    def name(self) -> str:
        parts = [self.stage] + [f"{k}={self.cell[k]}" for k in CELL_FIELDS if k in self.cell]
        return " ".join(parts)

    def typed_spec(self):
        """The spec as the stage's typed object (`jobs.config.JOB_SPECS[stage]`), parsed from its JSON form."""
        from jobs.config import JOB_SPECS
        return JOB_SPECS[self.stage].model_validate(self.spec)

    def dep_keys(self) -> list[str]:
        return [d.key for d in self.deps.values()]

    def to_json(self) -> dict:
        return {"key": self.key, "study": self.study, "stage": self.stage, "name": self.name, "cell": self.cell,
                "deps": {r: list(d) for r, d in self.deps.items()}, "resources": self.resources, "spec": self.spec}

    @staticmethod
    def from_json(d: dict) -> Job:
        deps = {r: Dep(*v) for r, v in d["deps"].items()}
        return Job(d["key"], d["study"], d["stage"], d["cell"], d["spec"], deps, d["resources"])


def job_key(stage: str, spec: dict, deps: dict) -> str:
    """Content address of a job; `deps` maps role -> Dep (or a bare key)."""
    keys = {r: (d.key if isinstance(d, Dep) else d) for r, d in deps.items()}
    blob = json.dumps({"stage": stage, "spec": spec, "deps": keys}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:20]
