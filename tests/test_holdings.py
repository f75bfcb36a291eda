"""A root without manifest.json (an older layout, or results copied in) says what it holds."""

import json
import os
import subprocess
import sys
from collections import Counter

import pyarrow.parquet as pq

from orchestrator.config import config_hash, load_profile
from orchestrator.grid import plan
from orchestrator.holdings import chosen_profile, holding_lines
from store.holdings import Held, holdings
from store.layout import Layout
from store.results import build_table

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
NEWER = ["device", "precision", "hardware", "step_s", "steps_wall_s"]   # columns the older layout did not write


def old_root(root, stages=("toy_data", "train"), profile="smoke"):
    """A root as the version before manifests left it: results only (no manifest.json, store-id or ledger/),
    written without the newer provenance columns and without artifact checksums."""
    cfg = load_profile("smoke")
    digest = config_hash(cfg)
    jobs = [j for j in plan(cfg, "act3") if j.stage in stages]
    for j in jobs:
        table = build_table(j.study, j.stage, j.key, [{**j.cell, "metric": "loss", "value": 0.5}],
                            {"profile": profile, "config_hash": digest, "code_version": "old"})
        path = root / "results" / f"study={j.study}" / f"stage={j.stage}" / f"{j.key}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table.drop_columns(NEWER), path)
    return jobs, digest


def cli(*args):
    return subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True,
                          timeout=600, env=ENV)


def test_status_on_a_root_of_the_older_layout_names_what_it_holds(tmp_path):
    root = tmp_path / "copied"                       # a folder name that names no profile
    jobs, digest = old_root(root)
    assert len(jobs) == 12 + 36 and not (root / "manifest.json").exists()
    p = cli("status", "--root", str(root), "--json")
    assert p.returncode == 0, p.stderr
    assert f"act3      toy_data              12 committed  profile smoke  config {digest} (= --profile smoke)" \
        in p.stderr
    assert f"act3      train                 36 committed  profile smoke  config {digest} (= --profile smoke)" \
        in p.stderr
    assert "planning with --profile smoke --study act3, the profile of 48 of its committed jobs" in p.stderr
    out = json.loads(p.stdout)
    assert out["profile"] == "smoke"
    cov = {(c["study"], c["stage"]): (c["done"], c["pending"], c["total"]) for c in out["coverage"]}
    assert cov[("act3", "toy_data")] == (12, 0, 12) and cov[("act3", "train")] == (36, 0, 36)
    assert cov[("act3", "probe")] == (0, 36, 36)       # not blocked: their inputs are committed
    assert {study for study, _ in cov} == {"act3"}      # the one study it holds
    assert {(h["study"], h["stage"]): (h["results"], h["profiles"], h["config_hashes"]) for h in out["holdings"]} == \
        {("act3", "toy_data"): (12, {"smoke": 12}, {digest: 12}), ("act3", "train"): (36, {"smoke": 36}, {digest: 36})}
    p = cli("status", "--root", str(root), "--profile", "local")   # an explicit profile is the user's choice
    assert p.returncode == 0 and "no manifest.json" not in p.stderr


def test_holdings_count_jobs_per_stage_with_their_profiles_and_hashes(tmp_path):
    old_root(tmp_path, stages=("toy_data",))
    old_root(tmp_path, stages=("train",), profile="local")     # copied in from another run, other hash note
    held = holdings(Layout(tmp_path))
    assert {k: (h.results, dict(h.profiles)) for k, h in held.items()} == \
        {("act3", "toy_data"): (12, {"smoke": 12}), ("act3", "train"): (36, {"local": 36})}
    profile, named = chosen_profile(held)
    assert profile == "local" and named == Counter({"local": 36, "smoke": 12})
    lines = holding_lines({("act3", "train"): Held(3, Counter({"smoke": 2, "x": 1}), Counter({"?": 1, "abc": 2}))})
    assert lines == ["  act3      train                  3 committed  profile smoke (2), x (1)  "
                     "config abc (other --set values, 2 jobs), ? (not recorded, 1 jobs)"]
