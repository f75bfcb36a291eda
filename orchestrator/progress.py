"""Live progress of a sweep: counts per study/stage, running jobs, ETA (to stderr)."""

from __future__ import annotations

import sys
import time
from collections import Counter, defaultdict

from workers.job import Job


def fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Prints one line per finished job and a summary line at most every `every` seconds."""

    def __init__(self, jobs: list[Job], done: set[str], out=sys.stderr, every: float = 15.0, slots: float = 1.0,
                 measured: dict[tuple[str, str], float] | None = None, clock=time.perf_counter,
                 t0: float | None = None) -> None:
        """`measured`: mean job wall per (study, stage) from earlier runs of this plan (committed
        jobs), used for the ETA until this run has timed that stage itself. `clock`: seconds. `t0`:
        when the run started on that clock (default now): "elapsed" counts from there, as the
        closing line's run time does, cluster start-up included."""
        self.out, self.every, self.slots = out, every, slots
        self.total = Counter((j.study, j.stage) for j in jobs)
        self.done = Counter((j.study, j.stage) for j in jobs if j.key in done)
        self.failed: Counter = Counter()
        # per (study, stage): a stage name alone is not a duration (act1/train ~4 s, act3/train ~90 s locally)
        self.walls: dict[tuple[str, str], list[float]] = defaultdict(list)
        self.measured = dict(measured or {})
        self.remaining = Counter((j.study, j.stage) for j in jobs if j.key not in done)
        self.n_total, self.n_done0 = len(jobs), len(done)
        self.clock = clock
        self.last = clock()
        self.t0 = self.last if t0 is None else t0
        self.running = 0
        self.inflight: dict[str, tuple[tuple[str, str], float]] = {}   # key -> ((study, stage), started at)
        self.reasons: dict[str, int] = {}   # a failure reason -> the line number that printed it in full
        print(f"plan: {len(jobs)} jobs, {len(done)} already committed, {len(jobs) - len(done)} to run", file=out)

    def started(self, job: Job) -> None:
        self.running += 1
        self.inflight[job.key] = ((job.study, job.stage), self.clock())

    def requeued(self, job: Job) -> None:
        """`job`'s task was lost with its node or cluster: it waits to be submitted again."""
        if self.inflight.pop(job.key, None) is not None:
            self.running -= 1

    def finished(self, job: Job, res: dict) -> None:
        """`job` ended; one that never started (refused before submission) was not in flight."""
        if self.inflight.pop(job.key, None) is not None:
            self.running -= 1
        self.remaining[(job.study, job.stage)] -= 1
        if res["status"] == "done":
            self.done[(job.study, job.stage)] += 1
            if not res.get("skipped"):
                self.walls[(job.study, job.stage)].append(res.get("wall_s", 0.0))
            status = f"done in {res.get('wall_s', 0.0):.1f}s"
        else:
            self.failed[(job.study, job.stage)] += 1
        n = sum(self.done.values()) + sum(self.failed.values())
        if res["status"] != "done":   # a reason many jobs share (a refusal of a stage's resources) is printed once
            reason = res.get("reason", "?")
            first = self.reasons.setdefault(reason, n)
            status = f"FAILED: {reason}" if first == n else f"FAILED: the reason of [{first}] above"
        print(f"[{n:>4}/{self.n_total}] {job.name} {status}", file=self.out, flush=True)
        self.tick(self.running, force=False)

    def mean_wall(self, stage: tuple[str, str]) -> float | None:
        """This run's mean job wall of (study, stage), else the earlier runs' (`measured`), else None."""
        walls = self.walls.get(stage)
        return sum(walls) / len(walls) if walls else self.measured.get(stage)

    def eta(self) -> tuple[float, list[str]] | None:
        """(remaining jobs of timed stages x their mean wall / slots, "study/stage" of those not timed yet).

        A job in flight counts for what its mean has left: the mean less the time it has run (not below 0).
        """
        left = {s: n for s, n in self.remaining.items() if n > 0}
        means = {s: self.mean_wall(s) for s in left}
        if all(m is None for m in means.values()):
            return None
        work = sum(n * means[s] for s, n in left.items() if means[s] is not None)
        now = self.clock()
        work -= sum(min(now - t, means[s]) for s, t in self.inflight.values() if means.get(s) is not None)
        unseen = sorted(f"{st}/{sg}" for (st, sg), m in means.items() if m is None)
        return work / max(1.0, self.slots), unseen

    def line(self) -> str:
        parts = [f"{st}/{sg} {self.done[(st, sg)]}/{n}" + (f" ({self.failed[(st, sg)]} failed)" if self.failed[(st, sg)] else "")
                 for (st, sg), n in sorted(self.total.items())]
        eta = self.eta()
        el = fmt_s(self.clock() - self.t0)
        tail = ""
        if eta is not None:
            tail = f" | ETA {fmt_s(eta[0])}" + (f" + untimed stages ({', '.join(eta[1])})" if eta[1] else "")
        return f"progress: {' | '.join(parts)} | in flight {self.running} (slots {self.slots:g}) | elapsed {el}{tail}"

    def tick(self, running: int, force: bool = False) -> None:
        self.running = running
        now = self.clock()
        if force or now - self.last >= self.every:
            self.last = now
            print(self.line(), file=self.out, flush=True)

    def close(self, summary) -> None:
        print(self.line(), file=self.out)
        verb = (f"stopped by {summary.cancelled} after" if getattr(summary, "cancelled", None) else
                "stopped after" if getattr(summary, "stopped", None) else "finished in")
        print(f"{verb} {fmt_s(summary.wall_s)}: {len(summary.done)} ran, {summary.skipped} skipped, "
              f"{len(summary.failed)} failed, {len(summary.blocked)} blocked", file=self.out, flush=True)


def failure_lines(failures: list[tuple[str, str, str]], more: str, shown: int = 3) -> list[str]:
    """Lines listing failed jobs (key, name, reason), indented: a reason one job has follows its job; a
    reason several share (a refusal of a stage's resources) is said once, with `shown` of its jobs
    and `more` naming where the rest are listed."""
    by_reason: dict[str, list[tuple[str, str]]] = {}
    for key, name, reason in failures:
        by_reason.setdefault(reason, []).append((key, name))
    lines = []
    for reason, group in by_reason.items():
        if len(group) == 1:
            lines.append(f"  {group[0][0][:12]} {group[0][1]}: {reason}")
            continue
        lines.append(f"  {len(group)} jobs: {reason}")
        lines += [f"    {key[:12]} {name}" for key, name in group[:shown]]
        if len(group) > shown:
            lines.append(f"    and {len(group) - shown} more ({more})")
    return lines
