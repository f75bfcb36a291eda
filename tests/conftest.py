"""Shared test fixtures."""

from collections.abc import Iterator

import pytest
import torch

# Modules that share the session-scoped `smoke_act1` root: under pytest-xdist they run on one worker.
SMOKE_ACT1_MODULES = {"test_e2e_act1", "test_e2e_act2", "test_e2e_finetune"}


def pytest_collection_modifyitems(config, items):
    """The suite runs on two pytest-xdist workers with `--dist loadgroup` (pyproject's addopts); each
    module is one group, so its module-scoped fixtures are built once and its tests keep their order.
    Most tests wait on subprocesses (Ray, MLflow, the CLI), so two workers keep both cores busy."""
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        item.add_marker(pytest.mark.xdist_group("smoke_act1" if module in SMOKE_ACT1_MODULES else module))


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Tiny models gain nothing from threads, and a busy machine makes thread barriers slow
    (one thread also fixes the order of reductions). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def smoke_act1(tmp_path_factory):
    """The whole smoke Act 1 grid run once through the real CLI (Ray, MLflow, Parquet), shared by the
    end-to-end tests of Act 1, Act 2 and fine-tuning: (root, the run's stderr). Tests that write
    into a root work on a copy (`copy_root`), so this one stays as the run left it."""
    import os
    import subprocess
    import sys
    root = tmp_path_factory.mktemp("smoke-act1") / "root"
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    p = subprocess.run([sys.executable, "-m", "orchestrator.cli", "run", "--profile", "smoke", "--study", "act1",
                        "--root", str(root)], capture_output=True, text=True, timeout=900, env=env)
    assert p.returncode == 0, f"{p.stdout}\n{p.stderr}"
    return root, p.stderr


def copy_root(src, dst):
    """A copy of a finished store root (results, artifacts, MLflow database, ledger) to run on."""
    import shutil
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("report", "driver.lock"))
    return dst
