"""ruff (configured in pyproject.toml) is clean over the whole project."""

import subprocess
import sys
from pathlib import Path


def test_ruff_clean():
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "ruff", "check", str(root)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
