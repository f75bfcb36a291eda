"""A store root on a pyarrow filesystem URI: S3 served by a local moto server on 127.0.0.1."""

import io
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow.fs as pafs
import pytest
from conftest import run_here

from store import ledger
from store.layout import Layout
from store.remote import COMPLETE, RemoteRoot, check_key
from store.results import committed_keys, is_committed, read_results, write_result

CREDS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3():
    """moto's S3 server on 127.0.0.1; yields (endpoint, S3FileSystem)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            assert proc.poll() is None and time.time() < deadline, "moto server did not start"
            time.sleep(0.2)
    fs = pafs.S3FileSystem(access_key="testing", secret_key="testing", endpoint_override=f"127.0.0.1:{port}",
                           scheme="http", region="us-east-1", allow_bucket_creation=True)
    yield f"127.0.0.1:{port}", fs
    proc.terminate()
    proc.wait(10)


@pytest.fixture
def bucket(s3, monkeypatch, tmp_path):
    endpoint, fs = s3
    name = f"b{time.time_ns() % 10**12}"
    fs.create_dir(name)
    for k, v in CREDS.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("ASYNCWM_CACHE", str(tmp_path / "cache-a"))
    uri = f"s3://{name}/runs?endpoint_override={endpoint}&scheme=http&region=us-east-1"
    return uri, fs, name


def test_store_roundtrip_on_s3(bucket, tmp_path, monkeypatch):
    uri, fs, name = bucket
    layout = Layout(uri).ensure()
    assert layout.remote is not None and layout.display == f"s3://{name}/runs"
    write_result(layout, "act3", "probe", "k1", [{"metric": "peak_separation", "value": 1.5, "rung": "F", "seed": 0}])
    write_result(layout, "act3", "train", "k2", [])                       # a zero-row commit still counts
    assert fs.get_file_info(f"{name}/runs/results/study=act3/stage=probe/k1.parquet").type == pafs.FileType.File
    assert committed_keys(layout) == {"k1", "k2"} and is_committed(layout, "act3", "probe", "k1")
    assert not is_committed(layout, "act3", "probe", "k2")
    df = read_results(layout, study="act3")
    assert df[["key", "metric", "value", "seed"]].to_dict("records") == \
        [{"key": "k1", "metric": "peak_separation", "value": 1.5, "seed": 0}]
    assert len(read_results(layout)) == 1 and read_results(layout, stage="train").empty
    ledger.record_failure(layout, "k3", {"stage": "probe"}, "ValueError: x", "tb")
    ledger.record_failure(layout, "k3", {"stage": "probe"}, "ValueError: y", "tb")
    assert [(f["key"], f["reason"], f["attempts"]) for f in ledger.failures(layout)] == [("k3", "ValueError: y", 2)]
    ledger.mark_running(layout, "k4", {"stage": "train"})
    assert [r["key"] for r in ledger.running(layout)] == ["k4"]
    ledger.clear_running(layout, "k4")
    ledger.clear_failure(layout, "k3")
    assert ledger.running(layout) == [] and ledger.failures(layout) == []

    # artifacts: a job's own folder is pushed; another node's cache pulls it whole, marked complete
    own = layout.artifacts_dir("train", "k2")
    (own / "best.json").write_text('{"epoch": 3}')
    (own / "sub").mkdir()
    (own / "sub" / "w.bin").write_bytes(b"\x00\x01")
    (own / ".best.json.tmp-1").write_text("partial")                      # temp files never travel
    assert layout.push_artifacts("train", "k2") == 2
    monkeypatch.setenv("ASYNCWM_CACHE", str(tmp_path / "cache-b"))
    other = Layout(uri)
    assert other.root != layout.root
    dep = other.artifacts_dir("train", "k2", create=False)
    assert (dep / "best.json").read_text() == '{"epoch": 3}' and (dep / "sub" / "w.bin").read_bytes() == b"\x00\x01"
    assert (dep / COMPLETE).exists() and not (dep / ".best.json.tmp-1").exists()
    assert not any(p.name.startswith(".best") for p in dep.parent.iterdir())   # no temp pull folder left
    assert not other.artifacts_dir("train", "missing", create=False).exists()


def cli(*args, env, timeout=600):
    return subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_cli_sweep_on_s3_root_two_caches(bucket, tmp_path):
    uri, fs, name = bucket
    env = {**os.environ, **CREDS, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_CACHE": str(tmp_path / "node-a"),
           "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver: the bucket is the subject, not Ray
    small = ["--profile", "smoke", "--study", "act3", "--set", "seeds=[0]", "--set", "act3.toy.episodes=20",
             "--set", "act3.worlds=[causal]", "--set", "act3.schedules=[jitter50]"]     # 1 toy_data, 3 train, 3 probe
    p = run_here("run", *small, "--root", uri, env=env, check=False)
    assert p.returncode == 2 and "--tracking-uri" in p.stderr                 # sqlite under a node cache: refused
    track = f"sqlite:///{tmp_path}/mlflow.db"
    p = run_here("run", *small, "--root", uri, "--tracking-uri", track, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    results = [i.path for i in fs.get_file_info(pafs.FileSelector(f"{name}/runs/results", recursive=True))
               if i.type == pafs.FileType.File]
    assert len(results) == 1 + 3 + 3                                     # toy_data, train, probe
    ckpts = [i.path for i in fs.get_file_info(pafs.FileSelector(f"{name}/runs/artifacts/train", recursive=True))
             if i.path.endswith("best.safetensors")]
    assert len(ckpts) == 3
    # "another node": an empty cache; a probe re-keyed by its budget must pull the checkpoints from S3
    env_b = {**env, "ASYNCWM_CACHE": str(tmp_path / "node-b")}
    p = run_here("run", *small, "--set", "act3.probe.pairs=3", "--root", uri, "--tracking-uri", track, env=env_b)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "3 ran, 4 skipped, 0 failed" in p.stderr
    pulled = list((tmp_path / "node-b").rglob("best.safetensors"))
    assert len(pulled) == 3 and all((q.parent / COMPLETE).exists() for q in pulled)
    p = cli("status", *small, "--set", "act3.probe.pairs=3", "--root", uri, "--json", env=env_b)
    assert p.returncode == 0, p.stderr
    p = cli("report", *small, "--set", "act3.probe.pairs=3", "--root", uri, env=env_b)
    assert p.returncode == 0 and "uploaded to s3://" in p.stdout, p.stdout + p.stderr
    with fs.open_input_stream(f"{name}/runs/report/tables/act3_probe.csv") as f:
        table = pd.read_csv(io.BytesIO(f.read()))
    assert len(table) == 2 and (table["n"] == 1).all()                  # the cell under both protocols
    assert not list(Path(tmp_path).rglob("*.parquet"))                  # results live in S3 only, never cached


@pytest.mark.parametrize("key", ["a//b.bin", "/etc/passwd", "../escape.bin", "a/../../escape.bin", "./a.bin",
                                 "a/./b.bin", "a/", "", "a/..", "x\0y"])
def test_pull_refuses_unsafe_object_keys_before_any_mkdir(tmp_path, monkeypatch, key):
    """A crafted key (empty part, '.', '..', absolute) is refused before anything is created."""
    remote = RemoteRoot("s3://bucket/runs?endpoint_override=127.0.0.1:9&scheme=http&region=us-east-1",
                        cache_base=tmp_path / "cache")
    monkeypatch.setattr(remote, "list_files", lambda rel, recursive=False: ["ok.bin", key])
    monkeypatch.setattr(remote, "read_bytes", lambda rel: pytest.fail(f"downloaded {rel!r}"))
    local = tmp_path / "dest" / "artifacts" / "train" / "k1"
    with pytest.raises(ValueError, match="refusing object key"):
        remote.pull_dir("artifacts/train/k1", local)
    assert not (tmp_path / "dest").exists() and not (tmp_path / "etc").exists()
    assert check_key("sub/w.bin", local) is None and check_key(".best.json.tmp-1", local) is None


def test_pull_refuses_a_key_through_a_symlink_out_of_the_destination(tmp_path):
    local = tmp_path / "dest"
    local.mkdir()
    (local / "link").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="outside the destination"):
        check_key("link/w.bin", local)


@pytest.fixture(params=["local", "s3"])
def store_fs(request, tmp_path):
    """The same StoreFS calls on both backends: a local folder and a moto bucket."""
    from store.roots import open_root
    if request.param == "local":
        return open_root(tmp_path / "root").fs
    bucket = request.getfixturevalue("bucket")
    return open_root(bucket[0]).fs


def test_store_fs_is_one_path_on_local_and_s3(store_fs):
    fs = store_fs
    fs.write_bytes("ledger/failed/k1.json", b'{"a": 1}')            # a folder that is not there yet
    fs.write_bytes("ledger/failed/k1.json", b'{"a": 2}')            # replaced whole
    assert fs.read_bytes("ledger/failed/k1.json") == b'{"a": 2}'
    assert fs.list_files("ledger/failed") == ["k1.json"]             # no temp name left behind
    with pytest.raises(FileNotFoundError):
        fs.read_bytes("ledger/failed/nope.json")
    with pytest.raises(FileNotFoundError):
        fs.delete_file("ledger/failed/nope.json")
    fs.put("artifacts/train/k/best.safetensors", b"x" * 7)
    fs.put("artifacts/train/k/sub/w.bin", b"yz")
    assert fs.sizes("artifacts/train/k") == {"best.safetensors": 7, "sub/w.bin": 2}
    moved = fs.move_tree("artifacts/train/k", "quarantine/t/artifacts/train/k")
    assert moved == ["quarantine/t/artifacts/train/k/best.safetensors", "quarantine/t/artifacts/train/k/sub/w.bin"]
    assert fs.sizes("artifacts/train/k") == {} and not fs.is_dir("artifacts/train/k")
    assert fs.read_bytes("quarantine/t/artifacts/train/k/sub/w.bin") == b"yz"
    fs.remove_tree("quarantine")
    assert fs.sizes("quarantine") == {} and fs.list_files("ledger/failed") == ["k1.json"]


def test_damage_on_s3_root_is_found_set_aside_in_the_bucket_and_recomputed(bucket, tmp_path):
    """A truncated result and a same-size garbage checkpoint in the bucket (node a's cache still holds the good
    copy): `verify` exits 1 naming both; `run` sets them aside under the bucket's quarantine before the probe
    that reads the checkpoint runs, recomputes both, and the rows equal the clean run's."""
    from store.results import read_results
    uri, fs, name = bucket
    env = {**os.environ, **CREDS, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_CACHE": str(tmp_path / "node-a"),
           "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver: the bucket is the subject, not Ray
    small = ["--profile", "smoke", "--study", "act3", "--set", "seeds=[0]", "--set", "act3.toy.episodes=20",
             "--set", "act3.worlds=[causal]", "--set", "act3.schedules=[jitter50]"]     # 1 toy_data, 3 train, 3 probe
    track = ["--tracking-uri", f"sqlite:///{tmp_path}/mlflow.db"]
    assert run_here("run", *small, "--root", uri, *track, env=env).returncode == 0
    values = ["key", "stage", "rung", "protocol", "metric", "value"]
    rows = lambda: read_results(Layout(uri))[values].sort_values(values[:5]).reset_index(drop=True)  # noqa: E731
    before = rows()
    plan = json.loads(cli("plan", *small, "--root", uri, "--json", env=env).stdout)["jobs"]
    probe = next(j for j in plan if j["stage"] == "probe")
    train = probe["deps"]["model"][1]
    base = f"{name}/runs"
    result = f"{base}/results/study=act3/stage=probe/{probe['key']}.parquet"
    ckpt = f"{base}/artifacts/train/{train}/best.safetensors"
    with fs.open_input_stream(result) as f:
        data = f.read()
    with fs.open_output_stream(result) as f:
        f.write(data[:-40])                                              # a torn upload
    size = fs.get_file_info(ckpt).size
    with fs.open_output_stream(ckpt) as f:
        f.write(b"\0" * size)                                            # same size: only the sha256 sees it

    p = cli("verify", "--root", uri, "--dry-run", env=env)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "verified 7 committed jobs" in p.stdout and "2 damaged (nothing moved)" in p.stdout
    assert f"damaged {probe['key'][:12]}" in p.stdout and "unreadable result file s3://" in p.stdout
    assert f"damaged {train[:12]}" in p.stdout and "sha256 differs" in p.stdout

    p = run_here("run", "--root", uri, *track, env=env, check=False)
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"damaged {probe['key'][:12]}" in p.stderr and f"damaged {train[:12]}" in p.stderr
    assert "2 ran, 5 skipped, 0 failed" in p.stderr and "Traceback" not in p.stderr
    kept = [i.path for i in fs.get_file_info(pafs.FileSelector(f"{base}/quarantine", recursive=True))
            if i.type == pafs.FileType.File]
    assert any(k.endswith(f"artifacts/train/{train}/best.safetensors") for k in kept)
    assert any(k.endswith(f"results/study=act3/stage=probe/{probe['key']}.parquet") for k in kept)
    assert any(k.endswith("reasons.json") for k in kept)
    pd.testing.assert_frame_equal(rows(), before)                        # recomputed: the same numbers
    p = cli("verify", "--root", uri, env=env)
    assert p.returncode == 0 and p.stdout.strip().endswith("all intact"), p.stdout + p.stderr


def test_check_quarantine_and_remove_act_on_the_bucket_not_the_cache(bucket):
    """The checks read the stored objects, quarantine moves them within the bucket, `remove_job` (invalidate)
    deletes them there; this node's cached copy of the artifacts goes with them."""
    from store.integrity import check_job, checksum_folder, has_artifacts, quarantine, remove_job
    uri, fs, name = bucket
    layout = Layout(uri).ensure()
    for key in ("k1", "k2"):
        own = layout.artifacts_dir("train", key)
        (own / "best.safetensors").write_bytes(b"w" * 64)
        layout.push_artifacts("train", key)
        write_result(layout, "act3", "train", key, [{"metric": "loss", "value": 0.25}], artifacts=checksum_folder(own))
    assert check_job(layout, "act3", "train", "k1", full=True) is None
    with fs.open_output_stream(f"{name}/runs/artifacts/train/k1/best.safetensors") as f:
        f.write(b"w" * 63)                                               # the cache still holds 64 good bytes
    (damage,) = [check_job(layout, "act3", "train", "k1")]
    assert damage.problems == (f"artifact s3://{name}/runs/artifacts/train/k1/best.safetensors: 63 bytes, 64 recorded",)
    target = quarantine(layout, [damage])
    assert target.startswith(f"s3://{name}/runs/quarantine/")
    moved = sorted(json.loads(layout.fs.read_bytes(target.split("/runs/", 1)[1] + "/reasons.json"))[0]["moved"])
    assert [m.rsplit("/quarantine/", 1)[1].split("/", 1)[1] for m in moved] == \
        ["artifacts/train/k1/best.safetensors", "results/study=act3/stage=train/k1.parquet"]
    assert committed_keys(layout) == {"k2"} and not has_artifacts(layout, "train", "k1")
    assert not (layout.root / "artifacts" / "train" / "k1").exists()    # the cached copy went too
    remove_job(layout, "act3", "train", "k2")
    assert committed_keys(layout) == set() and not has_artifacts(layout, "train", "k2")
    assert not (layout.root / "artifacts" / "train" / "k2").exists()
