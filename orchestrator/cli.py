"""`asyncwm` command line: plan | run | status | report | logs | query.

Which root and which jobs a command works on is `orchestrator.selection`'s rule (the flags
given, else what the root's manifest recorded). Subcommands that live in their own module
register themselves with `add_parser(subparsers)` and `set_defaults(func=cmd_…)`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter

from orchestrator.config import PROFILES, is_profile_file
from orchestrator.executor import EXECUTORS
from orchestrator.log import get
from orchestrator.run_cmd import cmd_run, resume_command  # noqa: F401 - resume_command re-exported
from orchestrator.selection import (
    Selection,
    add_format_args,
    add_selection_args,
    add_verbosity_args,
    open_selection,
    subcommand,
    write_csv,
)

_log = get("cli")

EXAMPLES = argparse.RawDescriptionHelpFormatter


class VersionAction(argparse.Action):
    """`--version`: the package version and the code version (git sha), computed only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib.metadata import version

        from orchestrator.driver import code_version
        print(f"asyncwm {version('asyncwm')} (code {code_version()})")
        parser.exit()


#: the commands cli.py itself runs: name -> (one-line help, examples)
CORE_COMMANDS: dict[str, tuple[str, list[str]]] = {
    "plan": ("expand the grid: jobs, keys, dependencies, state; runs nothing",
             ["asyncwm plan --profile paper --study act3 --json", "asyncwm plan --profile smoke --set train.epochs=3",
              "asyncwm plan                      # what the last root recorded",
              "asyncwm plan --profile smoke --format csv > jobs.csv"]),
    "run": ("run every job that is not committed yet (re-running resumes)",
            ["asyncwm run --profile smoke --study act3", "asyncwm run --profile smoke --set train.epochs=3",
             "asyncwm run --retry-failed        # resume the root's last run, re-running failed jobs",
             "asyncwm run --profile smoke -q    # only the closing summary (-v: also a line per job)"]),
    "status": ("coverage per study/stage, durations, running and interrupted jobs, failures",
               ["asyncwm status", "asyncwm status --root asyncwm-runs/smoke --json",
                "asyncwm status --profile smoke --study act3"]),
    "report": ("write tables, figures and report.md / report.html from the store",
               ["asyncwm report", "asyncwm report --root asyncwm-runs/smoke",
                "asyncwm report --profile local --study act1"]),
}

#: subcommand -> (its module, its one-line help); each module has add_parser(subparsers) (query:
#: add_query_parser) setting `func`; one line here registers a new one.
MODULE_COMMANDS: dict[str, tuple[str, str]] = {
    "logs": ("orchestrator.logs", "one job's cell, state, attempts, failure reason and traceback, and its log"),
    "invalidate": ("orchestrator.invalidate",
                   "remove the committed results of a stage (and their dependents) so `run` recomputes them"),
    "verify": ("orchestrator.verify", "check every committed job of a root: readable results, artifact checksums"),
    "query": ("orchestrator.query", "MLflow runs of a sweep as a table, CSV or JSON"),
}


def add_module_parser(sub, name: str, module: str) -> argparse.ArgumentParser:
    import importlib
    mod = importlib.import_module(module)
    if name != "query":
        return mod.add_parser(sub)
    q = mod.add_query_parser(sub)
    q.set_defaults(profile=None)   # the root as for every other command (`selection.root_arg`), so say so
    for action in q._actions:
        if action.dest == "profile":
            action.help = (f"one of {', '.join(PROFILES)}, or a profile file; names the default root "
                           "./asyncwm-runs/<profile>")
        elif action.dest == "root":
            action.help = ("store root (default $ASYNCWM_ROOT, else ./asyncwm-runs/<profile> when --profile is "
                           "given, else the root under ./asyncwm-runs/ that ran last)")
    q.formatter_class = EXAMPLES
    q.epilog = ("examples:\n  asyncwm query --study act3 --stage probe --filter rung=F --metric peak_separation --format csv\n"
                "  asyncwm query --study act2 --stage control --filter env=Ant-v4 --metric mean_return\n"
                "  asyncwm query --status FAILED")
    return q


def build_parser(chosen: str | None = None) -> argparse.ArgumentParser:
    """The parser; of the MODULE_COMMANDS only `chosen` (None: all) gets its real parser, the others a stub."""
    ap = argparse.ArgumentParser(prog="asyncwm", description="Sweep service for 'World Models Under Asynchronous "
                                 "Sensor Observations': plan, run, inspect and report the study grids.",
                                 formatter_class=EXAMPLES,
                                 epilog="examples:\n  asyncwm run --profile smoke --study act3\n  asyncwm status\n"
                                        "  asyncwm report")
    ap.add_argument("--version", action=VersionAction, help="print the version and exit")
    add_verbosity_args(ap)
    sub = ap.add_subparsers(dest="cmd", required=True)
    options = {
        "plan": [],
        "run": [(("--address",), {"default": None, "help": "address of an existing Ray cluster (default: start a "
                                  "local one)"}),
                (("--tracking-uri",), {"default": None, "help": "MLflow tracking URI (default "
                                       "sqlite:///<root>/mlflow.db)"}),
                (("--retry-failed",), {"action": "store_true", "help": "re-run jobs recorded as failed"}),
                (("--executor",), {"default": None, "choices": EXECUTORS,
                                   "help": "ray: jobs as Ray tasks (default, $ASYNCWM_EXECUTOR overrides); inline: "
                                           "every job in this process, one at a time, no Ray (for a debugger)"})],
        "status": [],
        "report": [(("--reference",), {"action": "append", "default": [], "metavar": "FILE.csv",
                                       "help": "published numbers to show beside the report table keyed like it "
                                               "(repeatable)"})],
    }
    for name, (summary, examples) in CORE_COMMANDS.items():
        p = subcommand(sub, name, summary, examples)
        add_selection_args(p)
        for flags, kwargs in options[name]:
            p.add_argument(*flags, **kwargs)
        if name in ("plan", "status"):
            add_format_args(p)
    # subcommands in their own modules, imported only when chosen (they may import pandas/pyarrow)
    for name, (module, summary) in MODULE_COMMANDS.items():
        if chosen is None or name == chosen:
            add_module_parser(sub, name, module)
        else:
            sub.add_parser(name, help=summary, add_help=False)
    return ap


def _subcommand(argv: list[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def _plain_warnings() -> None:
    """The store's own warnings (a damaged result file skipped) as one `asyncwm: warning:` line each, once, not
    Python's file:line form with a source line; others as Python shows them."""
    import warnings

    if getattr(warnings.showwarning, "asyncwm", False):   # main() called again in one process (tests)
        return
    shown, default = set(), warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        # by name: importing store.results (pyarrow) here would slow every command, --help included
        if category.__name__ != "DamagedResultWarning":
            return default(message, category, filename, lineno, file, line)
        if str(message) not in shown:
            shown.add(str(message))
            _log.warning(str(message))
        return None

    show.asyncwm = True
    warnings.showwarning = show


#: the options that may come before the command (all of them may come after it)
TOP_LEVEL = ("-h", "--help", "--version", "-q", "--quiet", "-v", "--verbose")


def _parse(argv: list[str]):
    """(parsed args, None), or (None, exit status) after saying why. Shell completion (argcomplete) answers
    here when the shell asks (it exits)."""
    first = next((a for a in argv if a not in TOP_LEVEL[3:]), None)
    if first is not None and first.startswith("-") and first not in TOP_LEVEL:
        # argparse would only say that a command is missing; say where the option goes
        commands = ", ".join([*CORE_COMMANDS, *MODULE_COMMANDS])
        print(f"usage: asyncwm COMMAND [options]\nasyncwm: error: {first!r} before a command: options come after "
              f"the command, one of {commands} (asyncwm --help)", file=sys.stderr)
        return None, 2
    if "_ARGCOMPLETE" in os.environ:   # the shell asks for completions: every command's real parser
        import argcomplete
        argcomplete.autocomplete(build_parser(None))
    parser = build_parser(_subcommand(argv) or "")
    args, extra = parser.parse_known_args(argv)
    if extra:   # said by the command's own parser: its usage line lists the options it does take
        commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        commands.choices[args.cmd].error(f"unrecognized arguments: {' '.join(extra)}")
    from orchestrator.log import setup
    setup(args.verbosity)
    return args, None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _plain_warnings()
    try:
        args, status = _parse(argv)
        if args is None:
            return status
        if args.cmd == "query":
            return cmd_query(args)
        if getattr(args, "func", None) is not None:
            return args.func(args)
        sel, status = open_selection(args, args.cmd, must_exist=args.cmd in ("status", "report"))
        if sel is None:
            return status
        if args.cmd == "plan":
            return cmd_plan(args, sel)
        if args.cmd == "run":
            return cmd_run(args, sel)
        if args.cmd == "status":
            from orchestrator.status import cmd_status
            return cmd_status(args, sel)
        if args.cmd == "report":
            return cmd_report(args, sel)
    except KeyboardInterrupt:
        print(file=sys.stderr)
        _log.warning("interrupted", extra={"tag": None})
        return 130
    except BrokenPipeError:   # `asyncwm logs KEY | head`: the reader left
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return 2


def cmd_query(args) -> int:
    """`query` on the same root as every other command (the manifest rule picks it)."""
    from orchestrator.query import cmd_query as run_query
    from orchestrator.selection import root_arg
    from store.redact import CredentialError
    if not args.tracking_uri:
        try:
            args.root = str(root_arg(args))
        except (CredentialError, ValueError) as exc:
            get("cmd.query").error(str(exc))
            return 2
    if args.profile is None or is_profile_file(args.profile):
        args.profile = "local"     # the root is resolved: the profile only named the default root
    # else a built-in name, or an unknown one that the query's own check refuses (exit 2)
    return run_query(args)


def cmd_plan(args, sel: Selection) -> int:
    from orchestrator.states import job_states, mark_blocked
    jobs, layout = sel.jobs, sel.layout
    states = mark_blocked(jobs, job_states(jobs, layout))
    counts = Counter((j.study, j.stage) for j in jobs)
    if args.fmt == "json":
        by_study: dict = {}
        for (st, sg), n in counts.items():
            by_study.setdefault(st, {})[sg] = n
        json.dump({"profile": sel.cfg.name, "study": sel.study, "root": layout.display, "counts": by_study,
                   "runs": [{"profile": p, "sets": s, "study": st} for p, s, st in sel.runs],
                   "states": dict(Counter(states.values())),
                   "jobs": [{**{k: v for k, v in j.to_json().items() if k != "spec"}, "state": states[j.key]}
                            for j in jobs]}, sys.stdout, indent=1)
        print()
        return 0
    if args.fmt == "csv":   # one row per job
        write_csv([{"key": j.key, "study": j.study, "stage": j.stage, "name": j.name, "state": states[j.key],
                    "deps": " ".join(f"{r}={d.key}" for r, d in j.deps.items())} for j in jobs])
        return 0
    for j in jobs:
        deps = ",".join(f"{r}={d.key[:8]}" for r, d in j.deps.items())
        print(f"{j.key[:12]}  {states[j.key]:<11} {j.name}" + (f"  <- {deps}" if deps else ""))
    print()
    for (st, sg), n in sorted(counts.items()):
        nd = sum(1 for j in jobs if j.study == st and j.stage == sg and states[j.key] == "done")
        print(f"{st:<9} {sg:<18} {n:>4} jobs  {nd:>4} done")
    print(f"total {len(jobs)} jobs; " + ", ".join(f"{k} {v}" for k, v in sorted(Counter(states.values()).items())))
    return 0


def cmd_report(args, sel: Selection) -> int:
    from analysis.reference import ReferenceError
    from orchestrator.reports import write_reports
    try:
        out = write_reports(sel.layout, sel.jobs, sel.cfg, references=args.reference, runs=sel.runs)
    except ReferenceError as exc:
        _log.error(str(exc))
        return 2
    for name, (table, missing) in ((k, v) for k, v in out.items() if k not in ("paths", "references", "uploaded")):
        if name == "verdicts":   # its rows read the other tables: say how many wait for missing cells
            from analysis.rules import INCOMPLETE
            waiting = int(table["reason"].astype(str).str.contains(INCOMPLETE, regex=False).sum())
            print(f"verdicts: {len(table)} rows" + (f", {waiting} undecided until their missing cells are in"
                                                     if waiting else ""))
            continue
        print(f"{name}: {len(table)} rows, {len(missing)} missing cells")
    for comparison in out.get("references", []):
        print(comparison.summary())
    print(f"report: {out['paths']['html']}")
    print(f"markdown: {out['paths']['md']}")
    if out.get("uploaded"):
        print(f"uploaded to {sel.layout.display}/report/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
