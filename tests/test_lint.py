"""ruff (configured in pyproject.toml) is clean over the whole project."""

import subprocess
import sys
from pathlib import Path


def test_ruff_clean():
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "ruff", "check", str(root)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr


def test_no_function_in_orchestrator_is_over_80_lines():
    """Issue 36: the driver's phases and the CLI's steps stay small enough to read (nested functions count
    on their own and inside their parent)."""
    import ast
    root = Path(__file__).resolve().parents[1] / "orchestrator"
    long = []
    for path in sorted(root.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno + 1 > 80:
                long.append(f"{path.name}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert long == []
