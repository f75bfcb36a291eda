"""Progress ETA: per-stage mean walls over the slots; untimed stages are named, not guessed."""

import io

from orchestrator.progress import Progress
from workers.job import Job


def job(stage, i):
    return Job(f"{stage}{i}", "act3", stage, {"seed": i}, {}, {}, {"num_cpus": 1, "num_gpus": 0})


def test_eta_hand_worked():
    jobs = [job("train", i) for i in range(4)] + [job("probe", i) for i in range(4)]
    out = io.StringIO()
    p = Progress(jobs, set(), out=out, slots=2)
    assert p.eta() is None
    p.started(jobs[0])
    p.finished(jobs[0], {"status": "done", "wall_s": 10.0})
    p.started(jobs[1])
    p.finished(jobs[1], {"status": "done", "wall_s": 30.0})
    work, unseen = p.eta()
    assert work == 2 * 20.0 / 2 and unseen == ["probe"]     # 2 trains left x mean 20 s over 2 slots
    assert "untimed stages (probe)" in p.line()
    p.finished(jobs[4], {"status": "failed", "reason": "x"})
    assert "1 failed" in p.line() and "FAILED: x" in out.getvalue()
