"""`asyncwm invalidate` and the stale-code flag of `status`.

That invalidated jobs are recomputed with the same numbers (through Ray, on a finished root) is
shown by `test_integrity.py::test_damaged_and_invalidated_jobs_are_set_aside_and_recomputed_in_one_run`,
which recomputes damaged and invalidated jobs in one run.
"""

import os
import subprocess
import sys

from orchestrator.config import load_profile
from orchestrator.driver import code_version
from orchestrator.grid import plan
from orchestrator.invalidate import job_code_changes, stale_code_lines
from store.integrity import artifact_folder, checksum_folder
from store.layout import Layout
from store.results import committed_keys, write_result

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
SETS = ["--set", "act3.toy.episodes=12", "--set", "seeds=[0]"]
FLAGS = ["--profile", "smoke", *SETS]


def cli(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                       timeout=900, env=ENV, stdin=subprocess.DEVNULL)
    if check and p.returncode != 0:
        raise AssertionError(f"asyncwm {' '.join(args)} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def fake_root(root, versions=None):
    """Every act3 job of the grid committed (one row, one artifact), without running anything."""
    layout = Layout(root)
    jobs = plan(load_profile("smoke", [s for s in SETS if s != "--set"]), "act3")
    for job in jobs:
        folder = artifact_folder(layout, job.stage, job.key)
        folder.mkdir(parents=True)
        (folder / "epoch.json").write_text("{}")
        write_result(layout, job.study, job.stage, job.key, [{**job.cell, "metric": "m", "value": 1.0}],
                     {"code_version": (versions or {}).get(job.stage, code_version())},
                     artifacts=checksum_folder(folder))
    return layout, jobs


def test_invalidate_lists_dependents_asks_then_removes(tmp_path):
    layout, jobs = fake_root(tmp_path / "root")
    root = str(layout.root)
    trains = {j.key for j in jobs if j.stage == "train" and j.cell["world"] == "reveal" and j.cell["rung"] == "F"}
    probes = {j.key for j in jobs if j.stage == "probe" and j.deps["model"].key in trains}
    assert len(trains) == 2 and len(probes) == 2
    args = ["invalidate", "--root", root, *FLAGS, "--study", "act3", "--stage", "train",
            "--filter", "world=reveal", "--filter", "rung=F"]
    p = cli(*args, check=False)                         # no terminal and no --yes: refuse, remove nothing
    assert p.returncode == 1 and "pass --yes" in p.stderr
    assert "would remove 4 committed results" in p.stdout
    assert all(k[:12] in p.stdout for k in trains | probes) and p.stdout.count("(dependent)") == 2
    assert len(committed_keys(layout)) == len(jobs)
    p = cli(*args, "--yes")
    assert "removing 4 committed results" in p.stdout and "would remove" not in p.stdout
    assert committed_keys(layout) == {j.key for j in jobs} - trains - probes
    assert "no MLflow database under" in p.stdout                 # a root without one: said, nothing to change
    for job in jobs:
        assert artifact_folder(layout, job.stage, job.key).exists() == (job.key not in trains | probes)
    assert "nothing to invalidate" in cli(*args, "--yes").stdout        # planned, already removed: exit 0
    p = cli("invalidate", "--root", root, *FLAGS, "--study", "act3", "--stage", "train", "--filter", "nope=1",
            check=False)
    assert p.returncode == 2 and "rung" in p.stderr
    # a value the plan has no cell with (valid in another study), or a stage the study does not have: exit 2,
    # so `invalidate … && asyncwm run` stops on the typo
    p = cli("invalidate", "--root", root, *FLAGS, "--study", "act3", "--stage", "train", "--filter", "env=Ant-v4",
            "--yes", check=False)
    assert p.returncode == 2 and "of the 12 planned act3/train jobs none matches env=Ant-v4" in p.stderr
    p = cli("invalidate", "--root", root, *FLAGS, "--study", "act3", "--stage", "collect", "--yes", check=False)
    assert p.returncode == 2 and "has no act3/collect jobs" in p.stderr
    # several filters after one --filter, as `query` takes them
    p = cli("invalidate", "--root", root, *FLAGS, "--study", "act3", "--stage", "probe", "--filter", "world=causal",
            "rung=F", check=False)
    assert p.returncode == 1 and "would remove 2 committed results" in p.stdout      # listed; no --yes: kept


def test_status_flags_stages_committed_by_other_code(tmp_path):
    layout, _ = fake_root(tmp_path / "root", versions={"train": "0123456789ab"})
    out = cli("status", "--root", str(layout.root), *FLAGS, "--study", "act3").stdout
    assert "committed by other code" in out
    flagged = out[out.index("committed by other code"):]
    assert "train" in flagged and "12 by 0123456789ab" in flagged and "probe" not in flagged
    assert "0123456789ab: cannot tell what changed since (not a commit of this checkout)" in flagged


def _git(repo, *args):
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True,
                          env=env).stdout.strip()


def test_other_code_is_judged_by_the_files_that_compute_results(tmp_path):
    """A commit that changed only docs leaves the results standing; one that changed a file under jobs/,
    workers/, configs/ or the pins (pyproject.toml) names it; a dirty or unknown version cannot be judged."""
    repo = tmp_path / "repo"
    for name in ("jobs/fit.py", "workers/runner.py", "configs/local.yaml", "pyproject.toml", "README.md",
                 "orchestrator/cli.py"):
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        (repo / name).write_text("v1\n")
    _git(repo, "init", "-q")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "one")
    first = _git(repo, "rev-parse", "--short=12", "HEAD")
    (repo / "README.md").write_text("v2\n")
    (repo / "orchestrator/cli.py").write_text("v2\n")
    _git(repo, "commit", "-qam", "docs and the CLI")
    assert job_code_changes(first, repo) == []
    (repo / "jobs/fit.py").write_text("v2\n")                       # uncommitted: the code as it is now
    assert job_code_changes(first, repo) == ["jobs/fit.py"]
    _git(repo, "commit", "-qam", "fit")
    (repo / "pyproject.toml").write_text("v2\n")
    assert job_code_changes(first, repo) == ["jobs/fit.py", "pyproject.toml"]
    _git(repo, "commit", "-qam", "pins")
    (repo / "configs/local.yaml").write_text("v2\n")
    assert job_code_changes(first, repo) == ["configs/local.yaml", "jobs/fit.py", "pyproject.toml"]
    assert job_code_changes(first + "-dirty", repo) == "it had uncommitted edits"
    assert job_code_changes("fedcba987654", repo) == "not a commit of this checkout"
    assert job_code_changes("asyncwm-0.1.0", repo) == "not a commit"
    second = _git(repo, "rev-parse", "--short=12", "HEAD")
    layout, _ = fake_root(tmp_path / "root", versions={"train": first, "probe": second})
    lines = "\n".join(stale_code_lines(layout, plan(load_profile("smoke", [s for s in SETS if s != "--set"]), "act3"),
                                        repo))
    assert f"12 by {first}" in lines and f"12 by {second}" in lines
    files = "jobs/, workers/, configs/, pyproject.toml, setup.sh"
    assert f"{first}: 3 file(s) of {files} differ (configs/local.yaml, jobs/fit.py, pyproject.toml)" in lines
    assert f"{second}: 1 file(s) of {files} differ (configs/local.yaml)" in lines
    _git(repo, "checkout", "-q", "--", "configs/local.yaml")
    lines = "\n".join(stale_code_lines(layout, plan(load_profile("smoke", [s for s in SETS if s != "--set"]), "act3"),
                                        repo))
    assert f"{second}: no file of {files} differs from it, so its results stand" in lines


def test_code_version_without_git_comes_from_the_image_build(monkeypatch):
    """An image has no .git: the commit it was built from (`ASYNCWM_CODE_VERSION`, set by the
    Dockerfile's CODE_VERSION build argument) names its rows, not the bare package version."""
    import subprocess

    import orchestrator.driver as driver

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(subprocess, "run", no_git)
    monkeypatch.setenv("ASYNCWM_CODE_VERSION", "0123456789ab")
    assert driver.code_version() == "0123456789ab"
    monkeypatch.setenv("ASYNCWM_CODE_VERSION", "")
    assert driver.code_version().startswith("asyncwm-")
