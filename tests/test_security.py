"""Nothing the store holds is unpickled (checkpoints load only as safetensors).

A malicious pickle (its `__reduce__` opens a marker file for writing) is planted where the loaders
look and beside it, in the shapes an attacker would pick: raw pickle bytes and a `torch.save` zip,
named `best.safetensors`, `best.pt`, `best.pkl`, ... Every loader either refuses the planted file
with an exception or ignores the file beside the real one; the marker is never created. A positive
control shows that the payload is live (plain `pickle.loads` does create its marker). The SAC job's
own resume point (jobs.sac_checkpoint: `ckpt/progress.json` + `ckpt/step-<n>/` JSON and safetensors) is
checked the same way, file by file, beside the pickled `model.zip` / `replay_buffer.pkl` that SB3's
own format would use.

An AST scan then shows that no module of the service imports a pickle-family module, calls
`torch.load` without `weights_only=True`, or calls SB3's unpickling loaders (`SAC.load`,
`load_replay_buffer`, `stable_baselines3.common.save_util`). (The loopback-only binding of the Ray cluster and the
MLflow server is checked with real processes in tests/test_topology.py.)
"""

from __future__ import annotations

import ast
import io
import json
import pickle
import shutil
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy
import torch
from safetensors import SafetensorError

from jobs.models.checkpoint import load_checkpoint as models_load_checkpoint
from jobs.models.checkpoint import load_tensors, model_tensors, save_tensors
from jobs.models.gpt import WorldModel, WorldModelConfig
from jobs.policy import ActorNet, load_policy, load_resume_point, train_policy
from jobs.sensing.dataset import Dataset
from jobs.train import load_checkpoint

REPO = Path(__file__).resolve().parents[1]


class Payload:
    """Unpickling this calls `open(marker, "w")`: the marker file appearing means code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def raw_pickle(marker: Path) -> bytes:
    return pickle.dumps({"model.weight": Payload(marker)})


def torch_zip(marker: Path) -> bytes:
    buf = io.BytesIO()
    torch.save({"state_dict": Payload(marker)}, buf)         # zip with data.pkl, as a .pt file is
    return buf.getvalue()


FORMATS = {"raw_pickle": raw_pickle, "torch_zip": torch_zip}


@pytest.fixture
def marker(tmp_path: Path) -> Path:
    m = tmp_path / "PWNED"
    yield m
    assert not m.exists(), "the planted pickle was executed"


def test_payload_is_live(tmp_path):
    """Positive control: unpickling the payloads does run code (so a missing marker means something)."""
    for name, make in FORMATS.items():
        m = tmp_path / f"control-{name}"
        blob = make(m)
        if name == "raw_pickle":
            pickle.loads(blob)
        else:
            assert zipfile.is_zipfile(io.BytesIO(blob))
            torch.load(io.BytesIO(blob), weights_only=False)
        assert m.exists(), name
    # torch.load(weights_only=True), the other allowed loader, refuses it
    m = tmp_path / "control-weights-only"
    with pytest.raises(pickle.UnpicklingError):
        torch.load(io.BytesIO(torch_zip(m)), weights_only=True)
    assert not m.exists()


# -- a small valid store: checkpoint, dataset, exported policy -------------------------------
def write_checkpoint(workdir: Path) -> WorldModel:
    cfg = WorldModelConfig(in_dim=5, out_dim=2, d_model=8, n_layer=1, n_head=2, context=4)
    model = WorldModel(cfg, torch.Generator().manual_seed(0))
    meta = {"model": asdict(cfg), "rung": "F", "norm": {"mean": [0.0, 0.0], "std": [1.0, 1.0]}, "epoch": 1}
    save_tensors(workdir / "best.safetensors", model_tensors(model), meta)
    return model


def write_dataset(directory: Path) -> Dataset:
    n, t, d, a = 3, 4, 2, 1
    ds = Dataset(np.zeros((n, t + 1, d), np.float32), np.zeros((n, t, a), np.float32), np.full(n, t, np.int64),
                 np.array([1, 2], np.int64), ("fast", "slow"), np.ones((n, t + 1, d), bool), {"m": 1})
    ds.save(directory)
    return ds


def write_policy(workdir: Path) -> None:
    from safetensors.torch import save_file

    net = ActorNet(3, 2, [4])
    workdir.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(workdir / "policy.safetensors"))
    (workdir / "policy.json").write_text(json.dumps({"obs_dim": 3, "act_dim": 2, "net_arch": [4],
                                                     "activation": "ReLU", "action_low": [-1, -1],
                                                     "action_high": [1, 1]}))


# -- planted in place of the file the loader reads: refused -----------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_checkpoint_loaders_refuse_a_pickle_named_safetensors(tmp_path, marker, fmt):
    workdir = tmp_path / "artifacts" / "train" / "k"
    workdir.mkdir(parents=True)
    (workdir / "best.safetensors").write_bytes(FORMATS[fmt](marker))
    (workdir / "best.json").write_text(json.dumps({"model": {}}))
    for load in (load_checkpoint, models_load_checkpoint):
        with pytest.raises(SafetensorError, match="[Hh]eader"):   # safetensors cannot parse the header
            load(workdir)
    with pytest.raises(SafetensorError):
        load_tensors(workdir / "best.safetensors")
    (workdir / "epoch.safetensors").write_bytes(FORMATS[fmt](marker))   # the resume point of a training
    from jobs.fit import resume
    with pytest.raises(SafetensorError):
        resume(workdir, {}, torch.nn.Linear(1, 1), torch.optim.SGD(torch.nn.Linear(1, 1).parameters(), lr=0.1))


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("name", ["best.pt", "best.pkl", "best.pth", "model.bin"])
def test_checkpoint_loaders_never_fall_back_to_or_open_a_pickle(tmp_path, marker, fmt, name):
    workdir = tmp_path / "k"
    workdir.mkdir()
    (workdir / name).write_bytes(FORMATS[fmt](marker))
    for load in (load_checkpoint, models_load_checkpoint):
        with pytest.raises(FileNotFoundError):          # only best.safetensors is a checkpoint
            load(workdir)
        with pytest.raises(SafetensorError):                  # named explicitly: parsed as safetensors, refused
            load(workdir / name)


@pytest.mark.parametrize("fmt", FORMATS)
def test_dataset_load_refuses_a_pickle(tmp_path, marker, fmt):
    d = tmp_path / "artifacts" / "toy_data" / "k"
    write_dataset(d)
    (d / "arrays.safetensors").write_bytes(FORMATS[fmt](marker))
    with pytest.raises(SafetensorError):
        Dataset.load(d)


@pytest.mark.parametrize("fmt", FORMATS)
def test_load_policy_refuses_a_pickle(tmp_path, marker, fmt):
    w = tmp_path / "artifacts" / "train_policy" / "k"
    write_policy(w)
    (w / "policy.safetensors").write_bytes(FORMATS[fmt](marker))
    with pytest.raises(SafetensorError):
        load_policy(w)


# -- planted beside a valid file: ignored ------------------------------------------------------
def test_pickles_beside_valid_artifacts_are_never_opened(tmp_path, marker):
    ck = tmp_path / "artifacts" / "train" / "k"
    model = write_checkpoint(ck)
    for name in ("best.pt", "best.pkl", "best.pth", "epoch.pt", "model.bin"):
        (ck / name).write_bytes(raw_pickle(marker) if name.endswith("pkl") else torch_zip(marker))
    for load in (load_checkpoint, models_load_checkpoint):
        loaded, meta = load(ck)
        assert meta["rung"] == "F"
        for (k, v), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
            assert k == k2 and torch.equal(v, v2)

    d = tmp_path / "artifacts" / "toy_data" / "k"
    ds = write_dataset(d)
    (d / "arrays.pkl").write_bytes(raw_pickle(marker))
    (d / "arrays.pt").write_bytes(torch_zip(marker))
    np.save(d / "arrays.npy", np.array([Payload(marker)], dtype=object), allow_pickle=True)
    back = Dataset.load(d)
    assert back.tiers == ds.tiers and np.array_equal(back.refresh, ds.refresh)

    w = tmp_path / "artifacts" / "train_policy" / "k"
    write_policy(w)
    (w / "policy.pt").write_bytes(torch_zip(marker))
    (w / "ckpt").mkdir()
    (w / "ckpt" / "replay_buffer.pkl").write_bytes(raw_pickle(marker))   # SB3's own resume files
    (w / "ckpt" / "model.zip").write_bytes(torch_zip(marker))
    policy = load_policy(w)
    assert policy(np.zeros((1, 3), np.float32)).shape == (1, 2)


# -- the SAC job's resume point (jobs.sac_checkpoint): JSON + safetensors, nothing else is read -
SAC_ENV, SAC_STEPS = "Walker2d-v4", 60
SAC_KW = {"policy_kwargs": {"net_arch": [8]}, "batch_size": 8, "learning_starts": 10}
SAC_FILES = ["progress.json", "step-30/state.json", "step-30/model.safetensors", "step-30/replay_buffer.safetensors"]


@pytest.fixture(scope="module")
def sac_ckpt(tmp_path_factory) -> Path:
    """A real resume point: SAC trained for 30 of 60 steps (20 updates), then stopped."""
    workdir = tmp_path_factory.mktemp("sac")
    out = train_policy(SAC_ENV, SAC_STEPS, 0, workdir, 30, 30, 1, sac_kwargs=SAC_KW, should_stop=lambda step: True)
    assert out.timesteps == 30 and not out.complete
    return workdir / "ckpt"


def load_sac(ckpt: Path):
    return load_resume_point(ckpt, SAC_ENV, 0, SAC_STEPS, SAC_KW)


def test_sac_resume_point_is_json_and_safetensors_only(sac_ckpt):
    files = sorted(str(p.relative_to(sac_ckpt)) for p in sac_ckpt.rglob("*") if p.is_file())
    assert files == sorted(SAC_FILES)
    for name in files:
        head = (sac_ckpt / name).read_bytes()[:2]
        assert head[:1] != b"\x80" and head != b"PK", name   # neither a pickle stream nor a torch.save zip
        if name.endswith(".json"):
            json.loads((sac_ckpt / name).read_text())
        else:
            assert safetensors.numpy.load_file(str(sac_ckpt / name))   # a plain safetensors file
    model, progress = load_sac(sac_ckpt)
    assert model.num_timesteps == progress["timesteps"] == 30 and model._n_updates == 20


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("name", SAC_FILES)
def test_sac_resume_loader_refuses_a_pickle_in_place_of_each_file(tmp_path, marker, fmt, name, sac_ckpt):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(sac_ckpt, ckpt)
    (ckpt / name).write_bytes(FORMATS[fmt](marker))
    with pytest.raises((SafetensorError, ValueError)):   # not safetensors; not JSON (Unicode/JSONDecodeError)
        load_sac(ckpt)


def test_sac_resume_loader_never_opens_pickles_beside_it_or_of_the_former_format(tmp_path, marker, sac_ckpt):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(sac_ckpt, ckpt)
    plants = {"model.zip": torch_zip, "replay_buffer.pkl": raw_pickle, "step-30/model.pt": torch_zip,
              "step-30/replay_buffer.pkl": raw_pickle, "step-30/optimizer.pth": torch_zip,
              "step-30.tmp/x.pkl": raw_pickle}
    for name, make in plants.items():
        (ckpt / name).parent.mkdir(exist_ok=True)
        (ckpt / name).write_bytes(make(marker))
    model, _ = load_sac(ckpt)                                  # beside the real files: ignored
    assert model.num_timesteps == 30
    # a checkpoint of the former format (SB3's cloudpickled zip + pickled buffer, progress.json naming
    # no state folder) is not a resume point: training starts over, and the pickles stay unread
    old = tmp_path / "old"
    (old / "ckpt").mkdir(parents=True)
    (old / "ckpt" / "progress.json").write_text(json.dumps({"timesteps": 30, "curve": [], "wall_s": 1.0}))
    for name in ("model.zip", "replay_buffer.pkl"):
        (old / "ckpt" / name).write_bytes(plants[name](marker))
    assert load_sac(old / "ckpt") is None
    out = train_policy(SAC_ENV, SAC_STEPS, 0, old, 30, 30, 1, sac_kwargs=SAC_KW, should_stop=lambda step: True)
    assert out.curve[0][0] == 30 and json.loads((old / "ckpt" / "progress.json").read_text())["state"] == "step-30"


# -- static scan of the service's code ---------------------------------------------------------
PICKLE_MODULES = {"pickle", "_pickle", "cPickle", "cloudpickle", "dill", "joblib", "shelve", "marshal"}
# SB3's loaders that unpickle: `<Algorithm>.load` (cloudpickled data in the zip), the replay buffer
SB3_ALGORITHMS = {"SAC", "TD3", "DDPG", "PPO", "A2C", "DQN", "BaseAlgorithm", "OffPolicyAlgorithm"}
SB3_PICKLE_CALLS = {"load_replay_buffer", "load_from_pkl", "load_from_zip_file", "json_to_data"}
SB3_PICKLE_MODULES = {"stable_baselines3.common.save_util"}
SCANNED = ("store", "analysis", "orchestrator", "workers", "jobs", "configs")


def unsafe_loads(source: str, filename: str = "<src>") -> list[str]:
    """Pickle-family imports, torch.load without weights_only=True, and pickle-enabling calls."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            found += [f"{where} import {a.name}" for a in node.names if a.name.split(".")[0] in PICKLE_MODULES]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PICKLE_MODULES:
            found.append(f"{where} from {node.module} import ...")
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "torch" and any(
                a.name == "load" for a in node.names):
            found.append(f"{where} from {node.module} import load")
        elif isinstance(node, ast.ImportFrom) and node.module in SB3_PICKLE_MODULES:
            found.append(f"{where} from {node.module} import ...")
        elif isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            owner = ast.unparse(func.value) if isinstance(func, ast.Attribute) else ""
            kw = {k.arg: k.value for k in node.keywords}
            if name == "load" and owner == "torch":
                wo = kw.get("weights_only")
                if not (isinstance(wo, ast.Constant) and wo.value is True):
                    found.append(f"{where} torch.load without weights_only=True")
            if name in ("read_pickle", "to_pickle", "__import__") or (name == "import_module" and node.args and (
                    isinstance(node.args[0], ast.Constant) and str(node.args[0].value) in PICKLE_MODULES)):
                found.append(f"{where} {name}(...)")
            if name in SB3_PICKLE_CALLS or (name == "load" and owner in SB3_ALGORITHMS):
                found.append(f"{where} {owner + '.' if owner else ''}{name}(...) (SB3 unpickles)")
            allow = kw.get("allow_pickle")
            if allow is not None and not (isinstance(allow, ast.Constant) and allow.value is False):
                found.append(f"{where} {name}(allow_pickle=...)")
    return found


def test_scanner_catches_what_it_looks_for():
    bad = ("import pickle\nimport cloudpickle as cp\nfrom pickle import loads\nfrom torch import load\n"
           "import torch\ntorch.load(f)\ntorch.load(f, weights_only=False)\ntorch.load(f, weights_only=flag)\n"
           "np.load(f, allow_pickle=True)\npd.read_pickle(f)\nimportlib.import_module('dill')\n"
           "SAC.load(p, env=env)\nmodel.load_replay_buffer(p)\n"
           "from stable_baselines3.common.save_util import load_from_pkl\nload_from_zip_file(p)\n")
    flagged = {int(hit.split(":")[1].split()[0]) for hit in unsafe_loads(bad)}
    assert flagged == set(range(1, 16)) - {5}, unsafe_loads(bad)   # every line but `import torch`
    ok = ("import torch\nimport json\ntorch.load(f, weights_only=True)\nnp.load(f)\njson.load(f)\nsafe_open(p)\n"
          "SAC('MlpPolicy', env)\nmodel.policy.load_state_dict(sd)\nDataset.load(d)\n")
    assert unsafe_loads(ok) == []


def test_service_code_never_unpickles():
    files = [f for pkg in SCANNED for f in sorted((REPO / pkg).rglob("*.py"))]
    assert len(files) > 20
    bad = [hit for f in files for hit in unsafe_loads(f.read_text(), str(f.relative_to(REPO)))]
    assert bad == [], bad
