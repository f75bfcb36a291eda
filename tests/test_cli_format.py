"""One CLI grammar: --format table|json|csv on plan/status/verify/logs/query with results on stdout and
messages on stderr; -q / -v on every command (before or after it); the progress a run shows at each
verbosity; the live view's width; the shipped job times behind the first run's ETA. No Ray: the
run goes through `fakes.FakeExecutor` (tests/test_driver_decisions.py's scripted cluster)."""

from __future__ import annotations

import csv
import io
import json
import re
from types import SimpleNamespace

import pytest
from fakes import FakeExecutor

from orchestrator import driver
from orchestrator.cli import build_parser, main
from store.layout import Layout

TINY = ["seeds=[0]", "act3.toy.episodes=12", "act3.schedules=[periodic]"]
RUN = ["run", "--profile", "smoke", "--study", "act3", *[a for s in TINY for a in ("--set", s)]]
SUMMARY = re.compile(r"^finished in \dm\d\ds: 14 ran, 0 skipped, 0 failed, 0 blocked$")


def fake_cluster(monkeypatch, root):
    monkeypatch.setattr(driver, "RayExecutor", lambda cfg, address: FakeExecutor(Layout(root), cpus=2))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A 14-job smoke Act 3 root run through the CLI on the scripted cluster, and one MLflow run for `query`."""
    from store.tracking import JobRun, init_tracking
    root = tmp_path_factory.mktemp("cli-format") / "root"
    with pytest.MonkeyPatch.context() as mp:
        fake_cluster(mp, root)
        assert main([*RUN, "--root", str(root), "-q"]) == 0
    layout = Layout(root)
    ids = init_tracking(layout.mlflow_uri, layout.mlartifacts, ["act3"])
    run = JobRun.start(layout.mlflow_uri, ids["act3"], "k" * 20, "probe rung=F seed=0",
                       {"study": "act3", "stage": "probe", "profile": "smoke", "rung": "F", "seed": "0"})
    run.log_metrics({"peak_separation": 1.5})
    run.finish()
    return root


def first_key(root) -> str:
    from store.results import committed_keys
    return sorted(committed_keys(Layout(root)))[0]


@pytest.mark.parametrize("command", ["plan", "status", "verify", "logs", "query"])
def test_format_json_and_csv_print_only_results_on_stdout(root, capsys, command):
    args = [command, *([first_key(root)] if command == "logs" else []), "--root", str(root)]
    for fmt in ("json", "csv", "table"):
        assert main([*args, "--format", fmt]) == 0, capsys.readouterr().err
        out, err = capsys.readouterr()
        assert "asyncwm:" not in out and "{" not in err          # messages and results each in their place
        if fmt == "json":
            data = json.loads(out)
            assert data if command != "query" else data[0]["run_name"] == "probe rung=F seed=0"
        elif fmt == "csv":
            rows = list(csv.DictReader(io.StringIO(out)))
            assert rows and all(None not in row for row in rows)
    if command in ("plan", "status"):   # --json stays: an alias of --format json
        assert main([*args, "--json"]) == 0
        assert json.loads(capsys.readouterr().out)


def test_a_warning_goes_to_stderr_while_the_json_on_stdout_stays_whole(root, capsys):
    assert main(["plan", "--root", str(root), "--profile", "smoke", "--study", "act1", "--format", "json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["study"] == "act1"
    assert err.startswith(f"asyncwm: warning: {root} records runs of [") and "using the flags given" in err
    assert main(["plan", "--root", str(root), "--profile", "smoke", "--study", "act1", "-q", "--format", "csv"]) == 0
    out, err = capsys.readouterr()
    assert "asyncwm: warning:" in err      # -q keeps warnings and errors


def test_verify_json_lists_the_damage(root, tmp_path, capsys):
    import shutil
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    key = first_key(copy)
    (result,) = copy.glob(f"results/*/*/{key}.parquet")
    result.write_bytes(b"not parquet")
    assert main(["verify", "--root", str(copy), "--dry-run", "--format", "json"]) == 1
    out, err = capsys.readouterr()
    data = json.loads(out)
    assert [d["key"] for d in data["damaged"]] == [key] and data["moved"] is False and data["verified"] == 14
    assert f"asyncwm: damaged {key[:12]}" in err


def test_quiet_and_verbose_come_before_or_after_the_command_and_not_both():
    for argv in (["-q", "status"], ["status", "-q"], ["--quiet", "status"], ["status", "--verbose"]):
        args = build_parser("status").parse_args(argv)
        assert args.verbosity == (-1 if "q" in "".join(argv).replace("status", "") else 1)
    assert build_parser("status").parse_args(["status"]).verbosity == 0
    with pytest.raises(SystemExit) as exc:
        build_parser("status").parse_args(["status", "-q", "-v"])
    assert exc.value.code == 2
    for name in ("plan", "run", "status", "report", "logs", "invalidate", "verify", "query"):
        helps = build_parser(name)._subparsers._group_actions[0].choices[name].format_help()
        assert "-q, --quiet" in helps and "-v, --verbose" in helps, name


def test_query_takes_the_same_study_values_and_a_repeated_filter():
    study = build_parser("status")._subparsers._group_actions[0].choices["status"]._option_string_actions["--study"]
    query = build_parser("query")._subparsers._group_actions[0].choices["query"]
    assert query._option_string_actions["--study"].metavar == "{" + ",".join(study.choices) + "}"
    assert query._option_string_actions["--study"].completer() == list(study.choices)
    args = build_parser("query").parse_args(["query", "--filter", "rung=F", "--filter", "seed=0", "world=causal"])
    assert args.filters == ["rung=F", "seed=0", "world=causal"]


def run_lines(monkeypatch, tmp_path, capsys, before: list[str], *after: str) -> list[str]:
    """The stderr lines of `asyncwm [before] run … [after]` (a fresh root), its stdout being empty."""
    root = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
    fake_cluster(monkeypatch, root)
    assert main([*before, *RUN, "--root", str(root), *after]) == 0
    out, err = capsys.readouterr()
    assert out == ""
    return err.splitlines()


def test_quiet_prints_only_the_summary_and_verbose_adds_a_line_per_job(tmp_path, monkeypatch, capsys):
    assert [SUMMARY.match(x) is not None for x in run_lines(monkeypatch, tmp_path, capsys, [], "-q")] == [True]
    assert [SUMMARY.match(x) is not None for x in run_lines(monkeypatch, tmp_path, capsys, ["-q"])] == [True]
    default = run_lines(monkeypatch, tmp_path, capsys, [])
    assert default[0] == "plan: 14 jobs, 0 already committed, 14 to run" and SUMMARY.match(default[-1])
    assert default[-2].startswith("progress: 14/14 done | in flight 0 (slots 2) | elapsed ")
    assert not [x for x in default if "done in" in x]
    verbose = run_lines(monkeypatch, tmp_path, capsys, [], "-v")
    per_job = [x for x in verbose if re.match(r"^\[ +\d+/14\] .* done in \d+\.\ds$", x)]
    assert len(per_job) == 14 and SUMMARY.match(verbose[-1])
    assert re.match(r"^asyncwm: 14 jobs planned on .*: --profile smoke --study act3 --set ", verbose[0])   # a debug line
    assert verbose[1] == default[0] and set(default) - set(verbose) <= {x for x in default if "elapsed" in x or "finished in" in x}


def test_the_live_view_stays_within_80_columns(monkeypatch):
    from orchestrator.estimates import estimates
    from orchestrator.progress import Progress
    from workers.job import Job
    monkeypatch.setenv("COLUMNS", "200")
    jobs = [Job(f"{st}{sg}{i}", st, sg, {"seed": i}, {}, {}, {"num_cpus": 1, "num_gpus": 0})
            for st, sg, n in (("finetune", "finetune", 162), ("act2", "reference_control", 9), ("act3", "train", 36))
            for i in range(n)]
    out = io.StringIO()
    shipped, said = estimates("local", "avx512_bf16")
    p = Progress(jobs, set(), out=out, slots=2, estimates={k: v for k, v in shipped.items() if k[1] != "train"},
                 estimated=said, live=True, verbosity=1)
    for j in jobs[:170]:
        p.started(j)
        p.finished(j, {"status": "done" if j.stage != "reference_control" else "failed", "wall_s": 2.0,
                       "reason": "a long reason " * 20})
    p.tick(0, force=True)
    p.close(SimpleNamespace(cancelled=None, stopped=None, wall_s=3.0, done=[], skipped=0, failed={}, blocked=[]))
    text = out.getvalue()
    assert "act3/train" in text and "finetune/finetune" not in text.split("study/stage")[-1]   # a finished stage goes
    assert "+ untimed stages (act3/train)" in text and "~ job times shipped for local on avx512_bf16" in text
    assert max(len(line) for line in text.splitlines()) <= 80, [x for x in text.splitlines() if len(x) > 80]


def test_cpu_kinds_and_the_shipped_job_times_name_stages_of_the_plan():
    from orchestrator.config import load_profile
    from orchestrator.estimates import _table, cpu_kind, estimates
    from orchestrator.grid import plan
    flags = "flags\t\t: fpu sse avx2 avx512f {}\n"
    assert cpu_kind(flags.format("avx512_bf16 amx_bf16 amx_tile"), {}) == "amx"
    assert cpu_kind(flags.format("avx512_bf16"), {}) == "avx512_bf16"
    assert cpu_kind(flags.format(""), {}) == "avx512"
    assert cpu_kind(flags.format("avx512_bf16 amx_bf16"), {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}) == "avx512"
    assert cpu_kind("flags : fpu sse avx2\n", {}) == "other"
    assert estimates("paper") == ({}, "no job times shipped for profile paper")
    assert estimates("local", "other")[1] == "job times shipped for local on avx512_bf16 (none measured on other)"
    assert estimates("local", "amx")[1] == "job times shipped for local on avx512_bf16 (none measured on amx)"
    for profile, kinds in _table().items():
        stages = {(j.study, j.stage) for j in plan(load_profile(profile), "all")}
        for kind in kinds:
            walls, said = estimates(profile, kind)
            assert said == f"job times shipped for {profile} on {kind}" and set(walls) == stages, (profile, kind)


def test_the_shell_completes_commands_options_and_their_values():
    """argcomplete, as bash asks it (COMP_LINE; the answer on fd 8)."""
    import os
    import subprocess
    import sys

    from orchestrator.selection import complete_profile
    assert complete_profile("sm") == ["smoke"]
    for line, want in (("asyncwm st", "status"), ("asyncwm status --format ", "table json csv"),
                       ("asyncwm query --study ", "act1 act2 act3 finetune all")):
        env = {**os.environ, "COMP_LINE": line, "COMP_POINT": str(len(line)), "_ARGCOMPLETE": "1",
               "_ARGCOMPLETE_IFS": " "}
        p = subprocess.run(["bash", "-c", f'"{sys.executable}" -m orchestrator.cli 8>&1 9>/dev/null'], env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.stdout.split() == want.split(), (line, p.stdout, p.stderr)
