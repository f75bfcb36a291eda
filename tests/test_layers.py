"""Layering rule: jobs/ is pure science (no ray, mlflow, pyarrow imports)."""

import ast
from pathlib import Path

FORBIDDEN = {"ray", "mlflow", "pyarrow", "store", "workers", "orchestrator"}


def test_jobs_import_no_plumbing():
    root = Path(__file__).resolve().parents[1] / "jobs"
    bad = []
    for f in root.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad += [f"{f.relative_to(root.parent)}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert not bad, bad
