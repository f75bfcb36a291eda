"""Layering rules, read from the source with `ast`.

Data flows one way: jobs (pure science) -> workers -> orchestrator; store is plumbing that jobs
never import, and the only package that imports MLflow, pyarrow or shutil (files, Parquet and
runs are touched through it); analysis reads the store and never runs jobs. No package imports one above it, no
two modules import each other (directly or through a longer circle), and no module is over 400
lines.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jobs", "workers", "orchestrator", "store", "analysis", "configs")
# package -> the project packages it may import (besides itself)
ALLOWED = {
    "jobs": set(),
    "configs": set(),
    "store": {"jobs"},                       # jobs.atomic, jobs.names only
    "workers": {"jobs", "store"},
    "analysis": {"jobs", "store"},
    "orchestrator": {"jobs", "store", "workers", "analysis", "configs"},
}
# store is the only code that touches the store's files, Parquet and MLflow (DESIGN's layer rule)
STORE_ONLY = {"mlflow", "pyarrow", "shutil"}
THIRD_PARTY_FORBIDDEN = {"jobs": {"ray", "mlflow", "pyarrow"}, "workers": STORE_ONLY, "orchestrator": STORE_ONLY,
                         "analysis": STORE_ONLY}
MAX_LINES = 400


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _imports(f: Path, modname: str) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:      # relative import
                base = modname.split(".")[: -node.level] if f.name != "__init__.py" else modname.split(".")
                names.append(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                names.append(node.module)
                names += [f"{node.module}.{a.name}" for a in node.names]
    return names


def test_jobs_import_no_plumbing():
    bad = []
    for mod, f in _modules().items():
        pkg = mod.split(".")[0]
        for name in _imports(f, mod):
            top = name.split(".")[0]
            if top in THIRD_PARTY_FORBIDDEN.get(pkg, ()):
                bad.append(f"{mod}: {name}")
    assert not bad, bad


def test_no_upward_imports():
    bad = []
    for mod, f in _modules().items():
        pkg = mod.split(".")[0]
        for name in _imports(f, mod):
            top = name.split(".")[0]
            if top in PACKAGES and top != pkg and top not in ALLOWED[pkg]:
                bad.append(f"{mod} imports {name}")
    assert not bad, bad


def test_store_uses_only_jobs_atomic_and_names():
    bad = [f"{mod} imports {name}" for mod, f in _modules().items() if mod.startswith("store")
           for name in _imports(f, mod) if name.startswith("jobs") and name.split(".")[:2] not in
           (["jobs", "atomic"], ["jobs", "names"], ["jobs"])]
    assert not bad, bad


def test_no_import_circles():
    mods = _modules()
    graph = {m: {n for n in _imports(f, m) if n in mods and n != m} for m, f in mods.items()}
    # a package's __init__ re-exporting its submodules is not a circle through its children
    for m in graph:
        graph[m] = {n for n in graph[m] if not (m.startswith(n + ".") and (mods[n].name == "__init__.py"))}
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = 1
        for n in graph[m]:
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack + [n])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_modules_stay_small():
    big = {mod: n for mod, f in _modules().items() if (n := len(f.read_text().splitlines())) > MAX_LINES}
    assert not big, big


def test_no_citations_of_documents_outside_the_repo():
    bad = [f"{f.relative_to(ROOT)}:{i}" for f in [*ROOT.glob("*/**/*.py"), *ROOT.glob("configs/*.yaml")]
           if ".venv" not in f.parts
           for i, line in enumerate(f.read_text().splitlines(), 1) if ("SPEC" + " §") in line or ("DESIGN" + " §") in line]
    assert not bad, bad
