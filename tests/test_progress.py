"""Progress ETA: mean walls per (study, stage) over the slots; untimed stages are named, not guessed."""

import io

from orchestrator.progress import Progress
from workers.job import Job


def job(stage, i, study="act3"):
    return Job(f"{study}{stage}{i}", study, stage, {"seed": i}, {}, {}, {"num_cpus": 1, "num_gpus": 0})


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
    assert work == 2 * 20.0 / 2 and unseen == ["act3/probe"]     # 2 trains left x mean 20 s over 2 slots
    assert "untimed stages (act3/probe)" in p.line()
    p.finished(jobs[4], {"status": "failed", "reason": "x"})
    assert "1 failed" in p.line() and "FAILED: x" in out.getvalue()
    # a reason another job's line gave in full is referred to by that line's number
    p.finished(jobs[5], {"status": "failed", "reason": "x"})
    p.finished(jobs[6], {"status": "failed", "reason": "y"})
    lines = out.getvalue().splitlines()
    assert lines[-3:] == ["[   3/8] probe seed=0 FAILED: x", "[   4/8] probe seed=1 FAILED: the reason of [3] above",
                          "[   5/8] probe seed=2 FAILED: y"]


def test_a_stage_name_two_studies_share_is_timed_per_study():
    """act1/train (seconds) and act3/train (minutes) are two durations, not one mean: the local run's
    ETA once multiplied 81 Act 1 trainings by the Act 3 mean (1 h 14 m shown, 32 min left)."""
    a3 = [job("train", i) for i in range(3)]
    a1 = [job("train", i, "act1") for i in range(5)]
    p = Progress(a3 + a1, set(), out=io.StringIO(), slots=2)
    p.finished(a3[0], {"status": "done", "wall_s": 90.0})
    work, unseen = p.eta()
    assert work == 2 * 90.0 / 2 and unseen == ["act1/train"]     # not (2 + 5) x 90 / 2
    p.finished(a1[0], {"status": "done", "wall_s": 4.0})
    p.finished(a1[1], {"status": "done", "wall_s": 6.0})
    work, unseen = p.eta()
    assert work == (2 * 90.0 + 3 * 5.0) / 2 and unseen == []


def test_earlier_runs_means_time_a_resumed_run_until_it_times_the_stage_itself():
    jobs = [job("train", i) for i in range(4)] + [job("probe", i) for i in range(2)]
    done = {jobs[0].key}                                             # committed by an earlier run
    p = Progress(jobs, done, out=io.StringIO(), slots=2, measured={("act3", "train"): 80.0})
    work, unseen = p.eta()
    assert work == 3 * 80.0 / 2 and unseen == ["act3/probe"]          # known before any job of this run ends
    p.finished(jobs[1], {"status": "done", "wall_s": 60.0})           # this run's own mean takes over
    assert p.eta()[0] == 2 * 60.0 / 2


def test_jobs_in_flight_count_for_what_their_mean_has_left():
    now = [0.0]
    jobs = [job("train", i) for i in range(5)]
    p = Progress(jobs, set(), out=io.StringIO(), slots=2, clock=lambda: now[0])
    p.started(jobs[0])
    now[0] = 40.0
    p.finished(jobs[0], {"status": "done", "wall_s": 40.0})              # mean 40 s
    p.started(jobs[1])
    p.started(jobs[2])
    now[0] = 55.0                                                       # they have run 15 s each
    assert p.eta() == ((4 * 40.0 - 2 * 15.0) / 2, [])                 # 65 s, not 80
    now[0] = 100.0                                                      # past the mean: nothing left, not less
    assert p.eta() == ((4 * 40.0 - 2 * 40.0) / 2, [])
    p.finished(jobs[1], {"status": "done", "wall_s": 60.0})           # mean 50 s; job 2 has run 60 s
    assert p.eta() == ((3 * 50.0 - 50.0) / 2, [])


def test_elapsed_counts_from_the_run_start_as_the_closing_line_does():
    """The cluster took 9 s to start before the first progress line: "elapsed" says 0m12s at 12 s into the run,
    the same clock as the closing "stopped by SIGINT after 0m12s" (it said 0m03s, from the cluster's start)."""
    from types import SimpleNamespace
    now, out = [9.0], io.StringIO()
    p = Progress([job("train", 0)], set(), out=out, clock=lambda: now[0], t0=0.0)
    now[0] = 12.0
    assert p.line().endswith("| elapsed 0m12s")
    p.close(SimpleNamespace(cancelled="SIGINT", wall_s=12.0, done=[], skipped=0, failed={}, blocked=[]))
    lines = out.getvalue().splitlines()[1:]                         # after the "plan: …" line
    assert "elapsed 0m12s" in lines[0] and lines[1].startswith("stopped by SIGINT after 0m12s")
