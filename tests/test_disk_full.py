"""Resources run out cleanly: a full disk stops the driver with one line, and the run resumes."""

import os
import shutil
import subprocess

import pytest
from conftest import run_here

ENV = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "ASYNCWM_EXECUTOR": "inline"}   # jobs in the driver (no Ray: not the subject)
GRID = ["--profile", "smoke", "--study", "act3", "--set", "act3.toy.episodes=12", "--set", "seeds=[0]"]


def cli(*args):
    """`asyncwm ARGS` in this process (conftest.run_here; its jobs inline)."""
    return run_here(*args, env=ENV, check=False)


def _can_mount() -> bool:
    return os.geteuid() == 0 and shutil.which("mount") is not None


def test_unwritable_root_is_one_line(tmp_path):
    p = cli("run", "--root", "/proc/x", *GRID)
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "/proc/x" in lines[0] and "Traceback" not in p.stderr


@pytest.mark.skipif(not _can_mount(), reason="needs root to mount a tmpfs")
def test_full_disk_stops_with_one_line_then_resumes(tmp_path):
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], check=True)
    try:
        root = mnt / "root"
        p = cli("run", "--root", str(root), *GRID)
        assert p.returncode == 1, p.stderr
        assert "Traceback" not in p.stderr, p.stderr
        assert "MB free" in p.stderr                                      # warned before it started
        stops = [line for line in p.stderr.splitlines() if line.startswith("asyncwm: stopped:")]
        assert len(stops) == 1, p.stderr
        assert "no space left on device" in stops[0] and str(root) in stops[0]
        assert f"resume with: asyncwm run --root {root}" in stops[0] and " of 28 jobs done" in stops[0]
        assert "free space, then resume" in stops[0]
        committed = sorted((root / "results").rglob("*.parquet"))
        subprocess.run(["mount", "-o", "remount,size=256m", str(mnt)], check=True)   # space is there again
        assert cli("verify", "--root", str(root)).returncode == 0   # committed stayed intact
        p = cli("run", "--root", str(root))
        assert p.returncode == 0, p.stderr
        assert len(list((root / "results").rglob("*.parquet"))) == 28
        assert set(committed) <= set((root / "results").rglob("*.parquet"))
        assert cli("verify", "--root", str(root)).returncode == 0
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_read_only_store_is_told_to_become_writable_not_to_free_space(tmp_path):
    import errno
    import io

    from orchestrator.resources import StoreUnwritable, stop_if_store_error
    from store.layout import Layout
    layout = Layout(tmp_path / "root")
    exc = OSError(errno.EROFS, "Read-only file system", str(layout.root / "results" / "x.parquet"))
    out = io.StringIO()
    with pytest.raises(StoreUnwritable):
        stop_if_store_error(exc, layout, [], out)
    line = out.getvalue().strip()
    assert line.startswith("asyncwm: stopped: read-only file system:") and "make the store writable, then resume" in line
