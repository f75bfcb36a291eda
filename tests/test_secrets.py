"""Credentials never leave the process, and the store is owner-only.

One distinctive secret is planted in every place a user could pass one: the root URI (user info,
each credential query key, a mistyped query key, an unparseable URI), the tracking URI (user info,
a query key) and the credential environment variables (the supported way). Every CLI command
(plan, run, status, report, query) runs as a subprocess with the credentials in its environment, and
again in this process with each credential-bearing URI it must refuse; then every file under the store root
(the MLflow database included) and every captured stdout/stderr is searched for the secret: zero
hits. The same smoke root shows the file modes (files 0600, folders 0700) and the override.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import run_here

from store import ledger
from store.layout import UMASK_ENV, Layout, store_umask
from store.redact import CredentialError, check_uri, display_uri, redact
from store.remote import RemoteRoot

REPO = Path(__file__).resolve().parents[1]
SECRET = "PlantedS3cret-9f2c7e"
SMALL = ["--profile", "smoke", "--study", "act3", "--set", "seeds=[0]", "--set", "act3.worlds=[reveal]",
         "--set", "act3.schedules=[periodic]", "--set", "act3.toy.episodes=20"]
#: The supported way: credentials in the environment (never printed or stored either).
SECRET_ENV = {"AWS_ACCESS_KEY_ID": "AKIAPLANTED0000", "AWS_SECRET_ACCESS_KEY": SECRET, "AWS_SESSION_TOKEN": SECRET,
              "MLFLOW_TRACKING_USERNAME": "planted", "MLFLOW_TRACKING_PASSWORD": SECRET}
#: (place, root URI or None, tracking URI or None): each is refused with exit 2.
REFUSED_URIS = [
    ("root URI user info", f"s3://AKIAPLANTED:{SECRET}@bucket/runs", None),
    ("root URI query secret_key", f"s3://bucket/runs?region=us-east-1&secret_key={SECRET}", None),
    ("root URI query access_key", f"s3://bucket/runs?access_key={SECRET}", None),
    ("root URI query session_token", f"s3://bucket/runs?session_token={SECRET}", None),
    ("tracking URI user info", None, f"http://user:{SECRET}@127.0.0.1:9/"),
    ("tracking URI query password", None, f"http://127.0.0.1:9/?password={SECRET}"),
]
#: Not credentials by name, but pyarrow's own error text would repeat the URI.
BAD_URIS = [
    ("root URI mistyped query key", f"s3://bucket/runs?endpoint_overide={SECRET}"),
    ("root URI that pyarrow cannot parse", f"s3://bu cket/runs?endpoint_override={SECRET}"),
]


def cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                          timeout=600, env=env, cwd=REPO)


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """Run every command with the secret planted everywhere; yields (root, outputs, places)."""
    tmp = tmp_path_factory.mktemp("secrets")
    root, cache = tmp / "root", tmp / "cache"
    env = {**os.environ, **SECRET_ENV, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_CACHE": str(cache),
           "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver (no Ray: not the subject)
    env.pop(UMASK_ENV, None)
    outputs: list[tuple[str, subprocess.CompletedProcess]] = []
    places: list[str] = []
    # the supported way: a local root, credentials in the environment; a real sweep
    for cmd in (["plan"], ["run"], ["status"], ["status", "--json"], ["plan", "--json"], ["report"], ["run"]):
        p = cli(*cmd, *SMALL, "--root", str(root), env=env)
        assert p.returncode == 0, p.stdout + p.stderr
        outputs.append((" ".join(cmd), p))
    p = cli("query", "--profile", "smoke", "--root", str(root), "--study", "act3", "--metric", "all", env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    outputs.append(("query", p))
    places.append("environment: " + ", ".join(sorted(SECRET_ENV)) + " (plan, run, status, report, query: exit 0)")
    # credentials in a URI: refused by every command that takes one
    for place, bad_root, bad_tracking in REFUSED_URIS:
        runs = []
        if bad_root is not None:
            runs = [[cmd, *SMALL, "--root", bad_root] for cmd in ("plan", "run", "status", "report")]
            runs.append(["query", "--profile", "smoke", "--root", bad_root])
        else:
            runs = [["run", *SMALL, "--root", str(root), "--tracking-uri", bad_tracking],
                    ["query", "--profile", "smoke", "--tracking-uri", bad_tracking]]
        for argv in runs:
            p = run_here(*argv, env=env, check=False)
            assert p.returncode == 2, (place, argv[0], p.stderr)
            assert "Traceback" not in p.stderr and "credentials inside the URI are refused" in p.stderr, p.stderr
            assert "environment" in p.stderr and ("AWS_SECRET_ACCESS_KEY" in p.stderr or
                                                  "MLFLOW_TRACKING_PASSWORD" in p.stderr), p.stderr
            outputs.append((f"{place}: {argv[0]}", p))
        places.append(f"{place} ({', '.join(a[0] for a in runs)}: exit 2)")
    for place, bad_root in BAD_URIS:
        for cmd in ("plan", "status"):
            p = run_here(cmd, *SMALL, "--root", bad_root, env=env, check=False)
            assert p.returncode == 2 and "Traceback" not in p.stderr and "cannot open store root" in p.stderr, \
                p.stderr
            outputs.append((f"{place}: {cmd}", p))
        places.append(f"{place} (plan, status: exit 2)")
    yield root, cache, outputs, places


def test_secret_appears_nowhere(planted, capsys):
    root, cache, outputs, places = planted
    with capsys.disabled():
        print("\nplaces the secret was planted:")
        for place in places:
            print(f"  - {place}")
    hits = [f"output of {name}" for name, p in outputs if SECRET in p.stdout + p.stderr]
    files = [f for base in (root, cache) if base.exists() for f in base.rglob("*") if f.is_file()]
    assert (root / "mlflow.db").is_file() and any(f.suffix == ".parquet" for f in files)
    hits += [str(f) for f in files if SECRET.encode() in f.read_bytes()]
    with capsys.disabled():
        print(f"searched {len(outputs)} captured outputs and {len(files)} files (mlflow.db included): "
              f"{len(hits)} hits")
    assert not hits


def test_store_is_owner_only(planted):
    root = planted[0]
    modes = {p: stat.S_IMODE(p.stat().st_mode) for p in [root, *root.rglob("*")]}
    assert {m for p, m in modes.items() if p.is_dir()} == {0o700}
    assert {m for p, m in modes.items() if p.is_file()} == {0o600}
    assert modes[root / "mlflow.db"] == 0o600 and modes[root / "ledger"] == 0o700


def test_umask_override_for_a_shared_group(tmp_path, monkeypatch):
    before = os.umask(0o022)
    try:
        monkeypatch.setenv(UMASK_ENV, "0027")
        layout = Layout(tmp_path / "shared").ensure()
        ledger.record_failure(layout, "k1", {"stage": "train"}, "ValueError: x")
        record = layout.ledger_dir / "failed" / "k1.json"
        assert stat.S_IMODE(record.stat().st_mode) == 0o640
        assert stat.S_IMODE(layout.results_dir.stat().st_mode) == 0o750
        monkeypatch.setenv(UMASK_ENV, "rw-r")
        with pytest.raises(ValueError, match=UMASK_ENV):
            store_umask()
        monkeypatch.delenv(UMASK_ENV)
        assert store_umask() == 0o077
    finally:
        os.umask(before)


# -- the pieces -------------------------------------------------------------------------------
@pytest.mark.parametrize("uri", [u for _, r, t in REFUSED_URIS for u in (r, t) if u])
def test_check_uri_refuses_without_repeating_the_uri(uri):
    with pytest.raises(CredentialError) as info:
        check_uri(uri, "--root")
    assert SECRET not in str(info.value) and "://" not in str(info.value)
    assert SECRET not in display_uri(uri) and "?" not in display_uri(uri) and "@" not in display_uri(uri)


def test_check_uri_passes_plain_uris_and_paths():
    for uri in ("/tmp/x", "sqlite:////tmp/x/mlflow.db", "http://127.0.0.1:5000", "s3://b/p?region=us-east-1&scheme=http",
                "file:///tmp/x"):
        assert check_uri(uri, "--root") == uri
    assert display_uri("s3://b/p?endpoint_override=h:1") == "s3://b/p"
    assert display_uri("sqlite:////tmp/x/mlflow.db") == "sqlite:////tmp/x/mlflow.db"


def test_remote_root_errors_hold_no_uri(monkeypatch):
    for _, uri in BAD_URIS:
        with pytest.raises(ValueError) as info:
            RemoteRoot(uri)
        assert SECRET not in str(info.value) and info.value.__cause__ is None and info.value.__suppress_context__


def test_redact_scrubs_text_and_environment(monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", SECRET)
    text = (f"Cannot parse URI: 's3://AK:{SECRET}@b/p?secret_key={SECRET}' at http://u:{SECRET}@h:1/x "
            f"and raw {SECRET}")
    assert SECRET not in redact(text) and "s3://***@b/p" in redact(text)
    assert redact("nothing here: s3://b/p?region=x") == "nothing here: s3://b/p?region=x"


def test_ledger_and_mlflow_scrub_what_they_store(tmp_path):
    from mlflow import MlflowClient

    from store.tracking import ERROR_TAG, JobRun, init_tracking

    layout = Layout(tmp_path / "root").ensure()
    leak = f"OSError: cannot reach s3://AK:{SECRET}@bucket/p?session_token={SECRET}"
    ledger.record_failure(layout, "k1", {"stage": "train", "note": [leak]}, leak, f"Traceback...\n{leak}\n")
    text = (layout.ledger_dir / "failed" / "k1.json").read_text()
    assert SECRET not in text and json.loads(text)["reason"].startswith("OSError: cannot reach s3://***@bucket/p")
    exp = init_tracking(layout.mlflow_uri, layout.mlartifacts_uri, ["act3"])["act3"]
    run = JobRun.start(layout.mlflow_uri, exp, "k1", "job", {"note": leak}, {"spec": {"uri": leak}})
    run.finish("FAILED", error=leak)
    data = MlflowClient(layout.mlflow_uri).get_run(run.run_id).data
    assert SECRET not in json.dumps({**data.tags, **data.params}) and "***" in data.tags[ERROR_TAG]
    assert SECRET.encode() not in layout.mlflow_db.read_bytes()
    with pytest.raises(CredentialError):
        JobRun.start(f"http://u:{SECRET}@127.0.0.1:9", exp, "k2", "job")


def test_worker_whose_store_fails_to_open_reports_no_raw_text(tmp_path):
    from workers.job import Job
    from workers.runner import execute

    job = Job(key="k" * 16, study="act3", stage="toy_data", cell={}, spec={}, deps={}, resources={"num_cpus": 1})
    for root in (f"s3://AK:{SECRET}@bucket/p", f"s3://bu cket/p?endpoint_override={SECRET}"):
        res = execute(job.to_json(), root, f"sqlite:///{tmp_path}/mlflow.db", "0", {})
        assert res["status"] == "failed" and SECRET not in json.dumps(res), res
