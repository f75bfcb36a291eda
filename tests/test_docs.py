"""The front door and the reference pages: the README's length, order and commands; docs/CLI.md current with the
CLI's own --help; links that resolve; no diary words in README or docs; LICENSE and a valid CITATION.cff; the
results page's blocks rewritten from a root by benchmarks/results_doc.py, numbers read from the root."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
MAIN = "./setup.sh && .venv/bin/asyncwm run --profile local && .venv/bin/asyncwm report --profile local"
TESTS = "./setup.sh && .venv/bin/python -m pytest -q"


def test_readme_is_short_and_gives_both_set_up_commands_first() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 150, len(lines)
    head = "\n".join(lines[:40])
    assert MAIN in head and TESTS in head
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").strip().splitlines()[-1]
    assert ci == TESTS, "the README's test command is exactly what .ci/run runs"
    titles = [line[3:] for line in lines if line.startswith("## ")]
    order = ["Set up", "Quick start", "Reproduce the paper on a cluster", "Commands", "Headline results",
             "Documentation"]
    assert [t for t in titles if any(t.startswith(o) for o in order)] == [
        next(t for t in titles if t.startswith(o)) for o in order]
    first_image = next(i for i, line in enumerate(lines) if line.startswith("!["))
    assert first_image < lines.index("## Set up")


def test_readme_commands_table_has_one_line_per_command() -> None:
    from orchestrator import cli

    text = README.read_text(encoding="utf-8")
    rows = re.findall(r"^\| `asyncwm (\w+)[^`]*` \|", text, re.M)
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "cmd")
    assert rows == list(sub.choices), rows


def test_cli_doc_is_current() -> None:
    p = subprocess.run([sys.executable, str(REPO / "docs" / "make_cli_doc.py"), "--check"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr + "\n(regenerate: python docs/make_cli_doc.py)"


def test_the_check_notices_a_stale_cli_doc(tmp_path, monkeypatch) -> None:
    sys.path.insert(0, str(REPO / "docs"))
    try:
        import make_cli_doc
    finally:
        sys.path.remove(str(REPO / "docs"))
    stale = tmp_path / "CLI.md"
    stale.write_text((REPO / "docs" / "CLI.md").read_text(encoding="utf-8").replace("--retry-failed", "--retry"))
    monkeypatch.setattr(make_cli_doc, "PAGE", stale)
    assert make_cli_doc.main(["--check"]) == 1
    assert make_cli_doc.main([]) == 0 and make_cli_doc.main(["--check"]) == 0


def test_no_diary_words_in_readme_or_docs() -> None:
    """What `grep -rniE 'issue [0-9]+|session' README.md docs/` checks: the docs describe the current state."""
    pattern = re.compile(r"issue [0-9]+|session", re.I)
    pages = [README, *(p for p in sorted((REPO / "docs").rglob("*")) if p.suffix in (".md", ".py", ".txt"))]
    hits = [f"{p.name}:{i}: {line}" for p in pages
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if pattern.search(line)]
    assert not hits, hits


@pytest.mark.parametrize("page", [README, REPO / "SECURITY.md", REPO / "CHANGELOG.md", *DOCS], ids=lambda p: p.name)
def test_relative_links_and_images_resolve(page: Path) -> None:
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    broken = [t for t in targets if not re.match(r"[a-z]+:", t) and not t.startswith("#")
              and not (page.parent / t.split("#")[0]).exists()]
    assert not broken, broken


def test_licence_citation_changelog_and_the_picture_exist() -> None:
    assert "MIT License" in (REPO / "LICENSE").read_text(encoding="utf-8")
    assert (REPO / "CHANGELOG.md").is_file() and (REPO / "SECURITY.md").is_file()
    cff = yaml.safe_load((REPO / "CITATION.cff").read_text(encoding="utf-8"))
    assert cff["cff-version"] == "1.2.0" and cff["message"] and cff["title"] and cff["authors"]
    assert all("name" in a or "family-names" in a for a in cff["authors"])
    paper = [r for r in cff["references"] if r["title"] == "World Models Under Asynchronous Sensor Observations"]
    assert len(paper) == 1 and paper[0]["type"] and paper[0]["authors"]
    image = re.search(r"!\[[^]]*\]\(([^)]+)\)", README.read_text(encoding="utf-8")).group(1)
    from PIL import Image
    with Image.open(REPO / image) as im:
        assert im.size[0] > 300 and im.size[1] > 200


def test_results_doc_writes_each_study_block_from_the_root(tmp_path) -> None:
    """A root with Act 3 results and a report: its block and the README's headline are rewritten with the numbers
    of the root's own tables; the blocks of studies the root lacks are left as they were."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from analysis.registry import REPORTS, write_study_reports
    from orchestrator.config import load_profile
    sys.path.insert(0, str(Path(__file__).parent))
    from test_report_html import study_inputs

    root = tmp_path / "root"
    inputs = study_inputs()
    write_study_reports(root / "report", [s for s in REPORTS if s.study == "act3"], inputs,
                        bounds=load_profile("local").verdicts)
    for i, stage in enumerate(("toy_data", "train", "probe")):
        f = root / "results" / "study=act3" / f"stage={stage}" / f"k{i}.parquet"
        f.parent.mkdir(parents=True)
        pq.write_table(pa.table({"key": [f"k{i}"], "study": ["act3"], "stage": [stage], "code_version": ["abc123"],
                                 "profile": ["local"], "started_at": [pd.Timestamp("2026-01-02T10:00Z")],
                                 "finished_at": [pd.Timestamp("2026-01-02T10:30Z")], "wall_s": [60.0 + i],
                                 "host": ["elsewhere"], "device": ["cpu"], "precision": ["bf16"],
                                 "hardware": ["Test CPU"]}), f)
    results, readme = tmp_path / "RESULTS.md", tmp_path / "README.md"
    shutil.copy(REPO / "docs" / "RESULTS.md", results)
    readme.write_text("intro\n<!-- headline begin -->\nOLD HEADLINE\n<!-- headline end -->\nend\n", encoding="utf-8")
    before = results.read_text(encoding="utf-8")
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "results_doc.py"), str(root), "--results",
                        str(results), "--readme", str(readme), "--picture", str(tmp_path / "pic.png")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    after = results.read_text(encoding="utf-8")

    def block(text: str, name: str) -> str:
        return re.search(f"<!-- results:{name} begin -->(.*?)<!-- results:{name} end -->", text, re.S).group(1)

    for other in ("act1", "act2", "finetune"):
        assert block(after, other) == block(before, other)
    act3 = block(after, "act3")
    assert "code version `abc123`" in act3 and "Test CPU cpu bf16 (3 jobs)" in act3 and "(hosts elsewhere)" in act3
    probe = pd.read_csv(root / "report" / "tables" / "act3_probe.csv")
    assert (root / "report" / "tables" / "act3_probe.md").read_text(encoding="utf-8").strip().splitlines()[-1] in act3
    head = readme.read_text(encoding="utf-8")
    assert "OLD HEADLINE" not in head and head.startswith("intro\n") and head.endswith("end\n")
    assert "\n\nEvery study of that run: Act 3: " in head and "\n\n**Reading** — " in head   # tally and reading line
    from analysis.render import format_value
    assert all(format_value(d) in head for d in probe["delta"])
    assert (tmp_path / "pic.png").is_file()
