"""Which root a command works on, and which jobs: the flags given, else what the root recorded.

Root: ``--root``, else ``$ASYNCWM_ROOT``, else ``./asyncwm-runs/<profile>`` when ``--profile``
is given, else the root under ``./asyncwm-runs/`` whose manifest records the latest run start,
else ``./asyncwm-runs/local``.

Jobs: with none of ``--profile``/``--set``/``--study`` given, a root with a manifest plans every
recorded (profile, sets, study) from its recorded config and takes the union, one job per (study,
stage, cell); a later run that plans a study differently replaces the earlier runs' jobs of that
study, and jobs computed from replaced ones are left out, with a one-line note (``run``: the last
recorded run only, i.e. it resumes); otherwise the flags plan the jobs (an omitted
profile is the last recorded one; on a root with no manifest, the root's folder name when it is a
built-in profile, else local; an omitted study is all), with a one-line warning when that differs
from the record. Except: `run` without --profile changes the last recorded run (its study unless
--study is given, its --set list with the given ones applied after).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from configs import PROFILES
from jobs.config import Profile
from orchestrator.config import ConfigError, is_profile_file, load_profile, profile_label, validate
from orchestrator.grid import STUDY_CHOICES, plan
from orchestrator.holdings import unrecorded_profile
from orchestrator.log import get, say
from orchestrator.schedule import dependents
from workers.job import Job

_log = get("selection")

DEFAULT_PROFILE = "local"
RUNS_DIR = "asyncwm-runs"
ROOT_ENV = "ASYNCWM_ROOT"


@dataclass
class Selection:
    layout: object                      # store.layout.Layout
    cfg: Profile                        # the config of the latest planned run
    jobs: list[Job]
    runs: list[tuple[str, list[str], str]] = field(default_factory=list)   # (profile, sets, study) planned
    recorded: list[dict] = field(default_factory=list)                    # the manifest's entries

    @property
    def profile(self) -> str:
        return self.runs[-1][0]

    @property
    def sets(self) -> list[str]:
        return self.runs[-1][1]

    @property
    def study(self) -> str:
        return self.runs[-1][2]


def subcommand(subparsers, name: str, help: str, examples: list[str], description: str | None = None):
    """A subcommand parser whose --help ends with `examples` (one command line each), with -q/-v."""
    p = subparsers.add_parser(name, help=help, description=description or help,
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="examples:\n" + "\n".join("  " + e for e in examples))
    add_verbosity_args(p, default=argparse.SUPPRESS)
    return p


FORMATS = ("table", "json", "csv")


def add_verbosity_args(p, default=0) -> None:
    """-q/--quiet and -v/--verbose (one of them). A subcommand's default is SUPPRESS, so that `asyncwm -q run`
    (the top level's flag) is not undone by the subcommand's default."""
    from orchestrator.log import QUIET, VERBOSE
    group = p.add_mutually_exclusive_group()
    group.add_argument("-q", "--quiet", dest="verbosity", action="store_const", const=QUIET, default=default,
                       help="only warnings, errors and results (`run`: only its closing summary)")
    group.add_argument("-v", "--verbose", dest="verbosity", action="store_const", const=VERBOSE, default=default,
                       help="also debug messages (`run`: also one line per finished job)")


def add_format_args(p) -> None:
    """--format table|json|csv (results on stdout) and --json, its alias for json."""
    p.add_argument("--format", dest="fmt", default="table", choices=FORMATS, type=choice("format", FORMATS),
                   help="how the results print on stdout (default table); messages go to stderr")
    p.add_argument("--json", dest="fmt", action="store_const", const="json", help="the same as --format json")


def write_csv(rows: list[dict], out=None, fields: list[str] | None = None) -> None:
    """`rows` as CSV on `out` (stdout) with a header: `fields`, else the union of their keys in first-seen order."""
    import csv
    fields = fields or list(dict.fromkeys(k for row in rows for k in row))
    writer = csv.DictWriter(out or sys.stdout, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: json.dumps(v) if isinstance(v, dict | list) else v for k, v in row.items()})


def choice(kind: str, allowed: tuple[str, ...]):
    """An argparse `type` for an option that also has `choices=allowed`: the error names the allowed values."""
    def check(value: str) -> str:
        if value not in allowed:
            raise argparse.ArgumentTypeError(f"unknown {kind} {value!r}; allowed: {', '.join(allowed)}")
        return value
    check.__name__ = kind
    return check


def add_selection_args(p, study: bool = True) -> None:
    """--profile, --study, --root, --set: omitted, they come from what the root recorded."""
    p.add_argument("--profile", default=None,
                   help=f"one of {', '.join(PROFILES)}, or a FILE.yaml naming `base: <profile>` and the fields it "
                        "changes (default: what the root recorded, else local)").completer = complete_profile
    if study:
        p.add_argument("--study", default=None, choices=STUDY_CHOICES, type=choice("study", STUDY_CHOICES),
                       help="which study's grid (default: what the root recorded, else all)")
    p.add_argument("--root", default=None,
                   help=f"store root (default $ASYNCWM_ROOT, else ./{RUNS_DIR}/<profile>, else the root under "
                        f"./{RUNS_DIR}/ that ran last)")
    p.add_argument("--set", dest="sets", action="append", default=None, metavar="KEY=VALUE",
                   help="override a profile field, e.g. --set train.epochs=3 (repeatable)")


def complete_profile(prefix: str = "", **_) -> list[str]:
    """Shell completion of --profile: the built-in names and the YAML files the prefix starts."""
    import glob
    return [*(name for name in PROFILES if name.startswith(prefix)),
            *sorted(glob.glob(prefix + "*.yaml") + glob.glob(prefix + "*.yml") + glob.glob(prefix + "*/"))]


def describe(profile: str, sets: list[str], study: str) -> str:
    """The flags of one run, as a user would type them."""
    words = ["--profile", profile, "--study", study] + [w for s in sets for w in ("--set", s)]
    return shlex.join(words)


def root_arg(args) -> str | Path:
    """The root the flags name (a URI kept as given, credentials refused), absolute."""
    from store.fs import root_location
    given = getattr(args, "root", None) or os.environ.get(ROOT_ENV) or None
    if given:   # a URI, a path, or a file:// URI (a local root too)
        return root_location(given)
    if getattr(args, "profile", None):
        return Path(RUNS_DIR, profile_label(args.profile)).resolve()
    from store.manifest import latest_root
    return (latest_root(Path(RUNS_DIR)) or Path(RUNS_DIR, DEFAULT_PROFILE)).resolve()


def _entry_plan(entry: dict) -> tuple[Profile, list[Job]]:
    """A recorded run's jobs from its recorded config (else its profile and sets, reloaded)."""
    try:
        cfg = validate(entry["config"])
    except (ConfigError, KeyError, TypeError):
        cfg = load_profile(entry["profile"], entry.get("sets") or [])
    return cfg, plan(cfg, entry.get("study", "all"))


def cell_id(job: Job) -> tuple:
    """What a job computes for, whatever the settings: its study, stage and cell (unique within a plan)."""
    return job.study, job.stage, json.dumps(job.cell, sort_keys=True)


def _record_of(entry: dict) -> tuple[str, list[str], str]:
    return str(entry.get("profile", "?")), list(entry.get("sets") or []), str(entry.get("study", "all"))


def merge_sets(recorded: list[str], given: list[str]) -> list[str]:
    """The recorded ``--set`` list with the given ones applied after it: a given ``key=value`` replaces every
    recorded (and earlier given) entry for that key, so going back to an earlier value works and the list
    does not grow with each change."""
    def key(item: str) -> str:
        return item.split("=", 1)[0].strip()

    out: list[str] = []
    for item in [*recorded, *given]:
        out = [s for s in out if key(s) != key(item)] + [item]
    return out


def select(args, command: str, layout, warn=None) -> Selection:
    """The jobs `command` works on for parsed `args` on `layout` (ConfigError on bad flags)."""
    warn = warn or sys.stderr
    from store.manifest import problem, read_runs
    recorded = read_runs(layout)
    if (why := problem(layout)) is not None:
        say(warn, f"{layout.display}/manifest.json cannot be read ({why}): the runs it recorded are "
            "not known here, so the flags (or the defaults) plan the jobs; a `run` keeps that file as "
            "manifest.json.unreadable-<time> before recording itself", logging.WARNING)
    explicit = any(getattr(args, name, None) is not None for name in ("profile", "sets", "study"))
    if recorded and not explicit:
        entries = recorded[-1:] if command == "run" else recorded
        cfg, jobs, runs = _recorded_union(entries, layout, warn)
        if cfg is not None:
            if command == "run":
                say(warn, f"resuming the last run recorded in {layout.display}: {describe(*runs[-1])}", logging.INFO)
            return Selection(layout, cfg, jobs, runs, recorded)
    # a root with no manifest: the profile its results name (saying what it holds), else its folder's name
    legacy, held_study = (None, None) if recorded or args.profile else unrecorded_profile(layout, warn)
    legacy = legacy or (layout.root.name if layout.root.name in PROFILES else DEFAULT_PROFILE)
    profile = args.profile or (str(recorded[-1].get("profile")) if recorded else legacy)
    sets, study = list(args.sets or []), args.study or held_study or "all"
    if command == "run" and recorded and not args.profile:
        # `run` without --profile changes the last recorded run: its study (unless --study is given) and
        # its --set list with the given ones applied after, so the `--set …` a failure suggests re-plans
        # that run, not every study of the profile with that run's own overrides dropped;
        # with --study, the last recorded run of that study (if any) is the one changed: its profile and --set
        same = [e for e in recorded if args.study is not None and _record_of(e)[2] == args.study]
        profile, last_sets, last_study = _record_of((same or recorded)[-1])
        sets, study = merge_sets(last_sets, sets), args.study or last_study
        say(warn, f"re-planning the last run recorded in {layout.display} with the flags given: "
            f"{describe(profile, sets, study)}", logging.INFO)
    cfg = load_profile(profile, sets)
    jobs_list = plan(cfg, study)
    if recorded:
        records = [_record_of(e) for e in recorded]
        labels = {profile_label(p) for p, _, _ in records}
        differs = (profile_label(profile) not in labels) if command == "run" else \
            (manifest_profile(profile), sets, study) not in records
        if differs:
            shown = "; ".join(dict.fromkeys(describe(*r) for r in records))
            say(warn, f"{layout.display} records runs of [{shown}]; using the flags given "
                f"({describe(profile, sets, study)})", logging.WARNING)
    return Selection(layout, cfg, jobs_list, [(profile, sets, study)], recorded)


def _recorded_union(entries: list[dict], layout, warn) -> tuple[Profile | None, list[Job], list]:
    """The union of the recorded runs `entries` (see the module docstring): the latest config planned, one
    job per (study, stage, cell), and the (profile, sets, study) of each run that still owns a job."""
    distinct: dict[tuple, dict] = {}
    for entry in entries:          # the latest entry of each distinct (profile, sets, study)
        profile, sets, study = _record_of(entry)
        distinct.pop((profile, tuple(sets), study), None)
        distinct[(profile, tuple(sets), study)] = entry
    # one job per (study, stage, cell). A later run that plans a study differently (other --set
    # values: some cell with another key) replaces every earlier job of that study it does not
    # plan itself, so no table mixes two settings; then any job computed from a replaced one goes
    jobs: dict[tuple, Job] = {}
    cfg, runs, owner, replaced, notes = None, [], {}, set(), Counter()
    for entry in distinct.values():
        try:
            cfg, planned = _entry_plan(entry)
        except ConfigError as exc:
            say(warn, f"skipping a recorded run ({describe(*_record_of(entry))}): {exc}", logging.WARNING)
            continue
        keys = {j.key for j in planned}
        changed = {j.study for j in planned if (e := jobs.get(cell_id(j))) is not None and e.key != j.key}
        for cid, job in list(jobs.items()):
            if job.study in changed and job.key not in keys:
                replaced.add(job.key)
                notes[describe(*_record_of(entry))] += 1
                del jobs[cid]
                owner.pop(cid, None)
        for job in planned:
            jobs[cell_id(job)] = job
            owner[cell_id(job)] = len(runs)
        runs.append(_record_of(entry))
    stale = {j.key for j in dependents(list(jobs.values()), replaced)} if replaced else set()
    for cid, job in list(jobs.items()):
        if job.key in stale:
            del jobs[cid]
            owner.pop(cid, None)
    runs = [r for i, r in enumerate(runs) if i in set(owner.values())]   # a run whose jobs all went: gone
    for latest, n in notes.items():
        say(warn, f"note: {n} jobs of earlier recorded runs of {layout.display} are not shown: the later run "
            f"[{latest}] plans their study differently" + (f", and {len(stale)} jobs computed from them are "
            "left out too" if stale else "") + " (pass --profile/--set/--study to pick a run)", logging.INFO)
    return cfg, list(jobs.values()), runs


def manifest_profile(profile: str) -> str:
    """How a run's profile is recorded: a built-in name, or a profile file's absolute path."""
    return str(Path(profile).resolve()) if is_profile_file(profile) else profile


def open_selection(args, command: str, must_exist: bool = False, err=None):
    """(Selection, None), or (None, exit status) after printing one error line.

    `must_exist`: a local root that does not exist is an error (status, report, logs).
    """
    err = err or sys.stderr
    if getattr(args, "profile", None) is not None:   # bad flags answer before the store (pyarrow) loads
        try:
            load_profile(args.profile, args.sets or [])
        except ConfigError as exc:
            say(err, f"{exc}", logging.ERROR)
            return None, 2
    from store.layout import Layout
    from store.redact import redact
    try:
        layout = Layout(root_arg(args))
    except ValueError as exc:   # credentials in a URI, an unreadable filesystem URI, a bad umask
        say(err, f"{redact(str(exc))}", logging.ERROR)
        return None, 2
    from store.layout import root_problem
    if (problem := root_problem(layout, must_exist, writes=command == "run")) is not None:
        say(err, f"{problem[1]}", logging.ERROR)
        return None, problem[0]
    if command != "run":   # `run` logs where its own --tracking-uri says; the others read where its runs logged
        from store.manifest import with_recorded_server
        layout = with_recorded_server(layout)
    try:
        sel = select(args, command, layout, warn=err)
        _log.debug(f"{len(sel.jobs)} jobs planned on {layout.display}: " + "; ".join(describe(*r) for r in sel.runs))
        return sel, None
    except ConfigError as exc:
        say(err, f"{exc}", logging.ERROR)
        return None, 2
