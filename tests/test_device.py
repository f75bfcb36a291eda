"""The device is what the job says; precision follows the hardware; a resume point stays on its device.

No GPU needed: CUDA is faked where a test needs torch to "see" one (a job reserving no GPU must not
even ask). The CUDA paths themselves run in tests/test_gpu.py (marked `gpu`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest
import torch
from mlflow import MlflowClient

from jobs import hardware
from jobs.device import CudaUnavailableError, autocast, job_device, resolve_device, resolve_precision
from jobs.models.checkpoint import load_tensors, save_tensors
from jobs.train import TrainConfig, train
from orchestrator.config import load_profile
from orchestrator.grid import plan
from store.layout import Layout
from store.ledger import failures
from store.results import read_results
from store.tracking import init_tracking
from workers.runner import execute
from workers.stages.common import place

pytestmark = pytest.mark.usefixtures("one_thread")
NO_CUDA = {"torch": "2.13.0+cu130", "torch_cuda": "13.0", "driver": "535.183.01", "cuda_visible_devices": "0",
           "available": False, "device_count": 0, "gpus": []}


def cuda_must_not_be_asked(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("a job reserving no GPU asked CUDA")
    for name in ("is_available", "device_count", "is_bf16_supported", "get_device_name"):
        monkeypatch.setattr(torch.cuda, name, refuse)


def fake_no_cuda(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(hardware, "cuda_facts", lambda: dict(NO_CUDA))


# ---- which device ----------------------------------------------------------------------------

@pytest.mark.parametrize("setting", ["auto", "cuda", "cpu"])
def test_a_job_reserving_no_gpu_runs_on_the_cpu_whatever_it_sees(monkeypatch, setting):
    cuda_must_not_be_asked(monkeypatch)        # torch "sees" a GPU only if it asks: it must not
    assert job_device(setting, 0) == "cpu" and job_device(setting, 0.0) == "cpu"


def test_a_job_reserving_a_gpu_needs_cuda_and_says_why(monkeypatch):
    fake_no_cuda(monkeypatch)
    with pytest.raises(CudaUnavailableError) as err:
        job_device("auto", 0.25)
    text = str(err.value)
    assert "torch 2.13.0+cu130 is built for CUDA 13.0" in text and "NVIDIA driver 535.183.01" in text
    assert "torch.cuda.is_available() is False" in text and "CUDA_VISIBLE_DEVICES='0'" in text
    with pytest.raises(CudaUnavailableError, match="device=cuda"):
        job_device("cuda", 1)
    assert job_device("cpu", 0.25) == "cpu"    # device: cpu keeps every job on the CPU, by choice
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert job_device("auto", 0.25) == "cuda" and job_device("cuda", 1) == "cuda"
    with pytest.raises(ValueError, match="device must be"):
        job_device("tpu", 1)


def test_the_reason_on_this_machine_names_torch_and_the_driver():
    if torch.cuda.is_available():
        pytest.skip("CUDA is usable here")
    reason = hardware.cuda_missing_reason()
    assert torch.__version__ in reason and "CUDA_VISIBLE_DEVICES" in reason and "driver" in reason
    with pytest.raises(CudaUnavailableError, match="cannot use"):
        resolve_device("cuda")


# ---- which precision -------------------------------------------------------------------------

def test_explicit_precisions_stay_and_auto_follows_the_device(monkeypatch):
    cuda_must_not_be_asked(monkeypatch)
    monkeypatch.setattr(hardware, "cpu_bf16_faster", lambda: False)
    assert resolve_precision("bf16", "cpu") == "bf16" and resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("auto", "cpu") == "fp32"
    monkeypatch.setattr(hardware, "cpu_bf16_faster", lambda: True)
    assert resolve_precision("auto", "cpu") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert resolve_precision("auto", "cuda") == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision("auto", torch.device("cuda", 0)) == "fp32"
    # a pre-Ampere GPU (V100, T4): torch emulates bf16 there and says so only when asked for native
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: including_emulation)
    assert resolve_precision("auto", "cuda") == "fp32"
    with pytest.raises(ValueError, match="unknown precision"):
        resolve_precision("fp16", "cpu")
    with pytest.raises(ValueError, match="unknown precision 'auto'"):
        autocast("cpu", "auto")                # compute code never sees "auto"


def test_cpu_flags_decide_the_clear_cases_and_a_probe_the_rest():
    assert hardware.bf16_rule(frozenset({"avx512f", "amx_bf16", "amx_tile"})) is True
    assert hardware.bf16_rule(frozenset({"avx2", "avx512f"})) is False
    assert hardware.bf16_rule(frozenset({"avx512f", "avx512_bf16"})) is None
    # under a oneDNN ISA cap the flags still list AMX but the kernels may not use it: measure
    assert hardware.bf16_rule(frozenset({"avx512f", "amx_bf16", "amx_tile"}), "AVX512_CORE") is None
    assert hardware.bf16_rule(frozenset({"avx2", "avx512f"}), "AVX512_CORE") is False


def test_the_isa_cap_is_read_as_onednn_reads_it(monkeypatch):
    for name in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        monkeypatch.delenv(name, raising=False)
    assert hardware.isa_cap() is None
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", "avx2")
    assert hardware.isa_cap() == "AVX2"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")    # the newer name wins
    assert hardware.isa_cap() == "AVX512_CORE"
    assert "oneDNN ISA capped at AVX512_CORE" in hardware.cpu_summary()
    assert hardware.hardware_label("cpu") == f"{hardware.cpu_model()} (oneDNN ISA capped at AVX512_CORE)"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "ALL")
    assert hardware.isa_cap() is None and hardware.hardware_label("cpu") == hardware.cpu_model()


def test_a_capped_isa_is_measured_and_cached_apart(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx512f", "avx512_bf16", "amx_bf16"}))
    calls = []
    monkeypatch.setattr(hardware, "matmul_rates", lambda: calls.append(1) or {"fp32": 154.0, "bf16": 33.0})
    assert hardware.cpu_bf16_decision()["bf16_faster"] is True and calls == []     # AMX, no cap: the flags say
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")
    capped = hardware.cpu_bf16_decision()
    assert capped["bf16_faster"] is False and capped["by"] == "measured matmul probe" and calls == [1]
    assert capped["isa_cap"] == "AVX512_CORE" and hardware.cpu_bf16_decision() == capped and calls == [1]
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    assert hardware.cpu_bf16_faster() is True and calls == [1]                    # each cap has its own cache
    assert len(list((tmp_path / "asyncwm").glob("precision-*.json"))) == 2


def test_the_cpu_verdict_is_measured_once_and_cached_per_host(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx512f", "avx512_bf16"}))
    calls = []
    monkeypatch.setattr(hardware, "matmul_rates", lambda: calls.append(1) or {"fp32": 140.0, "bf16": 35.0})
    first = hardware.cpu_bf16_decision()
    assert first["bf16_faster"] is False and first["by"] == "measured matmul probe" and first["gflops"]["bf16"] == 35.0
    assert hardware.cpu_bf16_decision() == first and calls == [1]       # the cache answers the second time
    (cached,) = (tmp_path / "asyncwm").glob("precision-*.json")
    assert json.loads(cached.read_text())["cpu"] == hardware.cpu_model()
    monkeypatch.setattr(hardware, "cpu_model", lambda: "another CPU")  # another CPU under the same name: measure
    monkeypatch.setattr(hardware, "matmul_rates", lambda: calls.append(2) or {"fp32": 70.0, "bf16": 900.0})
    assert hardware.cpu_bf16_faster() is True and calls == [1, 2]
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2"}))
    monkeypatch.setattr(hardware, "cpu_model", lambda: "a third CPU")
    assert hardware.cpu_bf16_decision()["by"] == "cpu flags" and calls == [1, 2]


def test_summaries_name_the_cpu_and_its_matmul_flags(monkeypatch):
    monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    assert hardware.cpu_model() in hardware.cpu_summary()
    assert set(hardware.matmul_flags(frozenset({"sse2", "avx2", "amx_bf16", "avx512f"}))) == {"avx2", "amx_bf16",
                                                                                               "avx512f"}
    assert hardware.hardware_label("cpu") == hardware.cpu_model()


# ---- the job as its stage sees it ------------------------------------------------------------

def test_auto_is_resolved_into_the_spec_the_stage_sees_and_the_key_stays(monkeypatch):
    cuda_must_not_be_asked(monkeypatch)
    monkeypatch.setattr(hardware, "cpu_bf16_faster", lambda: False)
    jobs = plan(load_profile("local"), "act3")
    tr = next(j for j in jobs if j.stage == "train")
    assert tr.spec["precision"] == "auto"
    staged, where = place(tr, "auto")
    assert staged.spec["precision"] == "fp32" and staged.key == tr.key and tr.spec["precision"] == "auto"
    assert where.provenance() == {"device": "cpu", "precision": "fp32", "hardware": hardware.hardware_label("cpu")}
    toy = next(j for j in jobs if j.stage == "toy_data")
    assert place(toy, "auto")[0] is toy and place(toy, "auto")[1].precision == "fp32"   # no world model: fp32


def test_smoke_stays_fp32_and_local_and_paper_choose_by_hardware():
    assert {j.spec.get("precision") for j in plan(load_profile("smoke"), "all")} <= {"fp32", None}
    for name in ("local", "paper"):
        assert load_profile(name).precision == "auto"
    paper = load_profile("paper")
    assert paper.resources.probe.num_gpus == 0 and paper.resources.train.num_gpus > 0


# ---- through the runner: provenance, MLflow tags, the failure ---------------------------------

@pytest.fixture
def toy_job(tmp_path):
    root = tmp_path / "root"
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    ids = init_tracking(uri, tmp_path / "mlartifacts", ["act3"])
    job = next(j for j in plan(load_profile("smoke"), "act3") if j.stage == "toy_data")
    return job, Layout(root), uri, ids["act3"]


def test_a_cpu_job_records_where_it_computed(monkeypatch, toy_job):
    job, layout, uri, exp = toy_job
    cuda_must_not_be_asked(monkeypatch)
    out = execute(job.to_json(), str(layout.root), uri, exp, {"profile": "smoke", "device": "auto"})
    assert out["status"] == "done", out
    rows = read_results(layout)
    assert len(rows) and (rows["device"] == "cpu").all() and (rows["precision"] == "fp32").all()
    assert (rows["hardware"] == hardware.hardware_label("cpu")).all()
    (run,) = MlflowClient(uri).search_runs([exp])
    assert run.data.tags["asyncwm.device"] == "cpu" and run.data.tags["asyncwm.precision"] == "fp32"
    assert run.data.tags["asyncwm.cpu"] == hardware.cpu_model()


def test_a_gpu_job_without_cuda_fails_with_its_reason(monkeypatch, toy_job):
    job, layout, uri, exp = toy_job
    fake_no_cuda(monkeypatch)
    gpu_job = replace(job, resources={**job.resources, "num_gpus": 0.5})
    out = execute(gpu_job.to_json(), str(layout.root), uri, exp, {"profile": "smoke", "device": "auto"})
    assert out["status"] == "failed" and out["reason"].startswith("CudaUnavailableError: device=cuda needs CUDA")
    assert "driver 535.183.01" in out["reason"]
    assert [f["key"] for f in failures(layout)] == [job.key] and not len(read_results(layout))
    (run,) = MlflowClient(uri).search_runs([exp])
    assert run.info.status == "FAILED"


def test_old_result_files_read_with_null_placement(tmp_path):
    """A root written before the placement columns existed still reads (they are null)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    path = tmp_path / "results" / "study=act3" / "stage=toy_data" / "k.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table({"key": ["k"], "study": ["act3"], "stage": ["toy_data"], "metric": ["m"],
                             "value": [1.0], "host": ["old"]}), path)
    rows = read_results(Layout(tmp_path))
    assert len(rows) == 1 and rows["host"][0] == "old" and pd.isna(rows["device"][0]) and pd.isna(rows["hardware"][0])


# ---- a resume point stays on the device kind it was written on ---------------------------------

def dataset():
    from tests.test_train import linear_dataset
    return linear_dataset()


TINY = {"d_model": 16, "n_layer": 1, "n_head": 2}
FAST = TrainConfig(batch_size=8, context=16, precision="fp32", lr=3e-3, weight_decay=0.01, grad_clip=1.0, device="cpu",
                   epochs=2)


def history(outcome) -> list[dict]:
    return [{k: v for k, v in h.items() if k != "wall_s"} for h in outcome.history]


def test_a_resume_point_of_another_device_starts_the_run_over(tmp_path, capsys):
    ds = dataset()
    straight = train(ds, "F", TINY, FAST, 0, tmp_path / "straight")
    first = train(ds, "F", TINY, FAST, 0, tmp_path / "moved", should_stop=lambda: True)
    assert first.epochs_run == 1
    path = tmp_path / "moved" / "epoch.safetensors"
    tensors, meta = load_tensors(path)
    assert meta["written_on"] == {"device": "cpu", "precision": "fp32"}
    save_tensors(path, tensors, {**meta, "written_on": {"device": "cuda", "precision": "fp32"}})  # "killed on a GPU"
    logged = []
    again = train(ds, "F", TINY, FAST, 0, tmp_path / "moved", log=lambda *point: logged.append(point))
    assert again.resumed_from_epoch == 0 and again.finished and history(again) == history(straight)
    assert ("restarted_other_device", 1.0, 0) in logged
    assert "not resuming it, starting over" in capsys.readouterr().err


def test_a_resume_point_without_a_device_record_resumes_as_before(tmp_path):
    ds = dataset()
    train(ds, "F", TINY, FAST, 0, tmp_path, should_stop=lambda: True)
    tensors, meta = load_tensors(tmp_path / "epoch.safetensors")
    save_tensors(tmp_path / "epoch.safetensors", tensors, {k: v for k, v in meta.items() if k != "written_on"})
    assert train(ds, "F", TINY, FAST, 0, tmp_path).resumed_from_epoch == 1


def test_resolve_device_keeps_its_meaning_for_direct_callers():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")


def test_images_cpu_for_every_service_but_the_gpu_workers():
    import yaml
    repo = Path(__file__).resolve().parents[1]
    services = yaml.safe_load((repo / "docker" / "compose.yaml").read_text())["services"]
    kinds = {name: s["build"]["args"]["KIND"] for name, s in services.items()}
    assert kinds.pop("ray-worker") == "cuda" and set(kinds.values()) == {"cpu"}
    assert services["ray-worker"]["image"] != services["ray-head"]["image"]
    assert "--require-cuda" in " ".join(services["ray-worker"]["entrypoint"])
    dockerfile = (repo / "docker" / "Dockerfile").read_text()
    assert "FROM base AS kind-cpu" in dockerfile and "FROM base AS kind-cuda" in dockerfile
    assert "FROM kind-${KIND} AS image" in dockerfile
    assert "ASYNCWM_TORCH_SPEC=torch==2.13.0+cu128" in dockerfile and "ASYNCWM_TORCH_SPEC=torch==2.13.0+cpu" in dockerfile
    assert dockerfile.count('-m jobs.hardware --expect-cuda "${cuda}"') == 1   # checked at build, for either kind


def test_a_committed_job_whose_mlflow_finish_fails_is_done_and_the_next_run_closes_it(monkeypatch, toy_job,
                                                                                      capsys):
    """MLflow going away between the commit and the run's finish: the job is done (the commit is the truth), no
    failure is recorded, and the reconcile of the next run turns the RUNNING run FINISHED."""
    from store import ledger
    from store.reconcile import reconcile_runs
    from store.tracking import JobRun
    job, layout, uri, exp = toy_job
    real = JobRun.finish

    def unreachable(self, status="FINISHED", error=None):
        if status == "FINISHED":
            raise RuntimeError("API request to /api/2.0/mlflow/runs/update failed with error code 503")
        return real(self, status, error)

    monkeypatch.setattr(JobRun, "finish", unreachable)
    out = execute(job.to_json(), str(layout.root), uri, exp, {"profile": "smoke", "device": "auto"})
    assert out["status"] == "done" and out["note"] == "MLflow run left RUNNING", out
    assert "committed, but its MLflow run could not be marked FINISHED" in capsys.readouterr().err
    assert ledger.failures(layout) == [] and len(read_results(layout))
    (run,) = MlflowClient(uri).search_runs([exp])
    assert run.info.status == "RUNNING"
    monkeypatch.undo()
    assert reconcile_runs(uri, [exp], committed={job.key}) == {"finished": 1, "killed": 0}
    assert MlflowClient(uri).get_run(run.info.run_id).info.status == "FINISHED"
