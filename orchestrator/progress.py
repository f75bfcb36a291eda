"""Progress of a sweep on stderr: counts per study/stage, running jobs, ETA.

Where stderr is a terminal, a compact live view (`rich`), redrawn in place within 80 columns:
one row per study/stage still running or pending (done / total, running, failed, the mean job
time it is timed with), and a footer with the totals, the elapsed time and the ETA. Elsewhere
(CI logs, files) a plain progress line every `every` seconds. What shows (:mod:`orchestrator.log`):

- ``-q``: only the closing summary (and the CLI's failure list after it);
- default: the "plan:" line, the view (or the periodic lines), a line per failed job, the summary;
- ``-v``: also one line per finished job.

The ETA counts each stage's remaining jobs at its mean job time over the slots: this run's mean
once it has timed the stage, else the mean of the root's jobs committed by earlier runs, else
the job time shipped with the profile for this CPU kind (:mod:`orchestrator.estimates`); a
stage with none of these is named as untimed.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import Counter, defaultdict

from orchestrator import log
from workers.job import Job

WIDTH = 80   # the live view's widest line


def fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def is_terminal(out) -> bool:
    """Whether `out` is an interactive terminal that can be redrawn (not a file, a pipe or TERM=dumb)."""
    import os
    try:
        return bool(out.isatty()) and os.environ.get("TERM", "") != "dumb"
    except (AttributeError, ValueError):
        return False


class Progress:
    """What a run shows while it runs: see the module docstring."""

    def __init__(self, jobs: list[Job], done: set[str], out=sys.stderr, every: float = 15.0, slots: float = 1.0,
                 measured: dict[tuple[str, str], float] | None = None, clock=time.perf_counter,
                 t0: float | None = None, estimates: dict[tuple[str, str], float] | None = None,
                 estimated: str = "", live: bool | None = None, verbosity: int | None = None) -> None:
        """`measured`: mean job wall per (study, stage) from earlier runs of this plan (committed
        jobs), used for the ETA until this run has timed that stage itself; `estimates`: the
        shipped job times used where neither has (`estimated`: where they come from). `clock`:
        seconds. `t0`: when the run started on that clock (default now): "elapsed" counts from
        there, as the closing line's run time does, cluster start-up included. `live`: the live
        view (default: where `out` is a terminal); `verbosity`: log.QUIET/NORMAL/VERBOSE (default:
        the CLI's -q / -v)."""
        self.out, self.every, self.slots = out, every, slots
        self.verbosity = log.verbosity() if verbosity is None else verbosity
        self.total = Counter((j.study, j.stage) for j in jobs)
        self.done = Counter((j.study, j.stage) for j in jobs if j.key in done)
        self.failed: Counter = Counter()
        # per (study, stage): a stage name alone is not a duration (act1/train ~4 s, act3/train ~90 s locally)
        self.walls: dict[tuple[str, str], list[float]] = defaultdict(list)
        self.measured = dict(measured or {})
        self.estimates, self.estimated = dict(estimates or {}), estimated
        self.remaining = Counter((j.study, j.stage) for j in jobs if j.key not in done)
        self.n_total, self.n_done0 = len(jobs), len(done)
        self.clock = clock
        self.last = clock()
        self.t0 = self.last if t0 is None else t0
        self.running = 0
        self.inflight: dict[str, tuple[tuple[str, str], float]] = {}   # key -> ((study, stage), started at)
        self.reasons: dict[str, int] = {}   # a failure reason -> the line number that printed it in full
        self.live = None
        if self.verbosity > log.QUIET:
            self.say(f"plan: {len(jobs)} jobs, {len(done)} already committed, {len(jobs) - len(done)} to run")
            if (is_terminal(out) if live is None else live) and len(done) < len(jobs):
                self.live = LiveView(self, out)

    def say(self, line: str) -> None:
        """A line above the live view, or on `out`."""
        if self.live is not None:
            self.live.print(line)
        else:
            print(line, file=self.out, flush=True)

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
        if self.verbosity >= log.VERBOSE or (res["status"] != "done" and self.verbosity > log.QUIET):
            self.say(f"[{n:>4}/{self.n_total}] {job.name} {status}")
        self.tick(self.running, force=False)

    def mean_wall(self, stage: tuple[str, str]) -> float | None:
        """This run's mean job wall of (study, stage), else the earlier runs' (`measured`), else the shipped
        estimate, else None."""
        walls = self.walls.get(stage)
        if walls:
            return sum(walls) / len(walls)
        return self.measured.get(stage, self.estimates.get(stage))

    def timed_by(self, stage: tuple[str, str]) -> str:
        """Where `mean_wall(stage)` comes from: "run", "root" (earlier runs), "shipped", or "" (untimed)."""
        return ("run" if self.walls.get(stage) else "root" if stage in self.measured else
                "shipped" if stage in self.estimates else "")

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
        work -= sum(min(now - t, means[s]) for s, t in list(self.inflight.values()) if means.get(s) is not None)
        unseen = sorted(f"{st}/{sg}" for (st, sg), m in means.items() if m is None)
        return work / max(1.0, self.slots), unseen

    def eta_text(self) -> str:
        """"ETA 4m10s", with "~" while a stage left is timed only by shipped estimates; "" when untimed."""
        eta = self.eta()
        if eta is None:
            return ""
        rough = any(self.timed_by(s) == "shipped" for s, n in self.remaining.items() if n > 0)
        return (f"ETA {'~' if rough else ''}{fmt_s(eta[0])}"
                + (f" + untimed stages ({', '.join(eta[1])})" if eta[1] else ""))

    def line(self) -> str:
        """The plain progress line: the totals, then each stage with jobs left, the elapsed time and the ETA."""
        n_done, n_failed = sum(self.done.values()), sum(self.failed.values())
        head = f"progress: {n_done}/{self.n_total} done" + (f", {n_failed} failed" if n_failed else "")
        parts = [f"{st}/{sg} {self.done[(st, sg)]}/{n}" + (f" ({self.failed[(st, sg)]} failed)" if self.failed[(st, sg)] else "")
                 for (st, sg), n in sorted(self.total.items()) if self.remaining[(st, sg)] > 0]
        eta = self.eta_text()
        return (" | ".join([head, *parts, f"in flight {self.running} (slots {self.slots:g})",
                            f"elapsed {fmt_s(self.clock() - self.t0)}"]) + (f" | {eta}" if eta else ""))

    def tick(self, running: int, force: bool = False) -> None:
        self.running = running
        if self.verbosity <= log.QUIET:
            return
        now = self.clock()
        if self.live is not None:
            if force or now - self.last >= 1.0:
                self.last = now
                self.live.refresh()
        elif force or now - self.last >= self.every:
            self.last = now
            print(self.line(), file=self.out, flush=True)

    def abandon(self) -> None:
        """The run ended without a summary (an exception): give the terminal back as it was."""
        if self.live is not None:
            self.live.stop(final=False)
            self.live = None

    def close(self, summary) -> None:
        if self.live is not None:
            self.live.stop()
            self.live = None
        elif self.verbosity > log.QUIET:
            print(self.line(), file=self.out)
        verb = (f"stopped by {summary.cancelled} after" if getattr(summary, "cancelled", None) else
                "stopped after" if getattr(summary, "stopped", None) else "finished in")
        print(f"{verb} {fmt_s(summary.wall_s)}: {len(summary.done)} ran, {summary.skipped} skipped, "
              f"{len(summary.failed)} failed, {len(summary.blocked)} blocked", file=self.out, flush=True)


def terminal_columns(out) -> int:
    """$COLUMNS, else the width of the terminal `out` is, else `WIDTH`."""
    with contextlib.suppress(ValueError):
        if (cols := int(os.environ.get("COLUMNS", "0"))) > 0:
            return cols
    try:
        return os.get_terminal_size(out.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return WIDTH


class LiveView:
    """The terminal view of a `Progress`, redrawn in place by `rich` (at most `WIDTH` columns)."""

    def __init__(self, progress: Progress, out) -> None:
        from rich.console import Console
        from rich.live import Live
        self.progress = progress
        self.console = Console(file=out, width=min(WIDTH, terminal_columns(out)), highlight=False)
        # redrawn from the driver's loop (`tick`), not from a thread of rich's: the counters change only there
        self.live = Live(self.render(), console=self.console, auto_refresh=False, transient=False,
                         redirect_stdout=is_terminal(sys.stdout), redirect_stderr=True)
        self.live.start()

    def print(self, line: str) -> None:
        self.console.print(line, markup=False, highlight=False, soft_wrap=False, overflow="ellipsis", crop=True)

    def refresh(self) -> None:
        self.live.update(self.render(), refresh=True)

    def stop(self, final: bool = True) -> None:
        if final:
            self.live.update(self.render(), refresh=True)
        self.live.stop()
        if not self.console.is_terminal:   # (a terminal's view ends its last line itself)
            self.console.file.write("\n")

    def render(self):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text
        p = self.progress
        table = Table(box=None, pad_edge=False, show_edge=False, header_style="bold", expand=False)
        for name, justify in (("study/stage", "left"), ("done", "right"), ("run", "right"), ("fail", "right"),
                              ("job time", "right")):
            table.add_column(name, justify=justify, no_wrap=True, overflow="ellipsis")
        running = Counter(stage for stage, _ in list(p.inflight.values()))
        left = [(s, n) for s, n in sorted(p.total.items()) if p.remaining[s] > 0]
        for (st, sg), n in left:
            mean, by = p.mean_wall((st, sg)), p.timed_by((st, sg))
            timed = "" if mean is None else f"{'~' if by == 'shipped' else ''}{mean:.1f}s"
            table.add_row(f"{st}/{sg}", f"{p.done[(st, sg)]}/{n}", str(running[(st, sg)] or ""),
                          str(p.failed[(st, sg)] or ""), timed)
        finished = len(p.total) - len(left)
        n_done, n_failed = sum(p.done.values()), sum(p.failed.values())
        if not left:   # the last redraw: nothing runs or waits
            return Text(f"{n_done}/{p.n_total} done" + (f", {n_failed} failed" if n_failed else "")
                        + f" · {fmt_s(p.clock() - p.t0)} elapsed · all {finished} stages finished", overflow="fold")
        eta = p.eta_text() or "ETA once a job has run"
        eta, _, untimed = eta.partition(" + ")
        lines = [f"{n_done}/{p.n_total} done" + (f", {n_failed} failed" if n_failed else "")
                 + f" · {p.running} running, {p.slots:g} slots · {fmt_s(p.clock() - p.t0)} elapsed · {eta}"]
        notes = ([f"{finished} stage{'s' if finished > 1 else ''} finished"] if finished else []) + \
            ([f"~ {p.estimated}"] if "~" in eta else [])
        if notes:
            lines.append("; ".join(notes))
        if untimed:
            lines.append(f"+ {untimed}")
        return Group(table, *(Text(line, overflow="fold", no_wrap=False) for line in lines))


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
