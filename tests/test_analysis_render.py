"""Rendering: number formatting, CSV round trip, Markdown/LaTeX text, atomic writes, report."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.render import format_value, md_text, missing_section, tex_escape, to_markdown, write_table
from analysis.report import Section, budget_section, table_section, write_report


def _table() -> pd.DataFrame:
    return pd.DataFrame({
        "env": ["Ant-v4", "pooled"],
        "tier_name": ["slow_tier", "a&b%#"],
        "A-ZOH": [2.484138299, math.nan],
        "F": [12345.678, 0.000012345],
        "delta": [-0.1234567, 1.0 / 3.0],
        "n": np.array([3, 0], dtype=np.int64),
    })


@pytest.mark.parametrize(
    ("value", "text"),
    [(2.484138299, "2.484"), (12345.678, "12346"), (0.0012345, "0.001234"), (-0.5, "-0.5000"),
     (0.0, "0"), (1.2345e-6, "1.234e-06"), (3, "3"), (np.int64(27), "27"), (math.nan, "—"),
     (None, "—"), (math.inf, "inf"), ("cutoff", "cutoff")],
)
def test_format_value(value: object, text: str) -> None:
    assert format_value(value) == text


def test_csv_round_trip(tmp_path: Path) -> None:
    df = _table()
    paths = write_table(df, tmp_path / "tables", "act1_prediction", "Prediction (zoh_skill)")
    assert set(paths) == {"csv", "md", "tex"}
    assert all(p.is_file() and p.parent == tmp_path / "tables" for p in paths.values())
    assert paths["csv"].name == "act1_prediction.csv"
    back = pd.read_csv(paths["csv"])
    pd.testing.assert_frame_equal(back, df, check_dtype=False, check_exact=True)


def test_markdown_text(tmp_path: Path) -> None:
    md = write_table(_table(), tmp_path, "t", "Caption here")["md"].read_text(encoding="utf-8")
    lines = md.strip().splitlines()
    assert lines[0] == "**Caption here**"
    assert lines[2] == "| env | tier_name | A-ZOH | F | delta | n |"
    assert lines[3] == "|---|---|---:|---:|---:|---:|"
    assert lines[4] == "| Ant-v4 | slow_tier | 2.484 | 12346 | -0.1235 | 3 |"
    assert lines[5] == "| pooled | a&b%# | — | 1.234e-05 | 0.3333 | 0 |"


def test_markdown_escapes_pipes() -> None:
    assert "a\\|b" in to_markdown(pd.DataFrame({"x": ["a|b"]}))


def test_latex_text(tmp_path: Path) -> None:
    tex = write_table(_table(), tmp_path, "t", "50% of runs_x")["tex"].read_text(encoding="utf-8")
    assert r"\begin{tabular}{llrrrr}" in tex
    assert r"\toprule" in tex and r"\midrule" in tex and r"\bottomrule" in tex
    assert r"\caption{50\% of runs\_x}" in tex
    assert r"env & tier\_name & A-ZOH & F & delta & n \\" in tex
    assert r"pooled & a\&b\%\# & --- & 1.234e-05 & 0.3333 & 0 \\" in tex
    assert tex_escape("a_b&c%d#e") == r"a\_b\&c\%d\#e"
    assert tex_escape("interval > 0; TOST +-bound, x<y") == r"interval \textgreater{} 0; TOST $\pm$bound, x\textless{}y"
    assert tex_escape("profile `verdicts_a`, Δ(ttr) −1 → 2") == r"profile \texttt{verdicts\_a}, $\Delta$(ttr) $-$1 $\to$ 2"


def test_atomic_overwrite_leaves_no_temp(tmp_path: Path) -> None:
    write_table(_table(), tmp_path, "t", "first")
    write_table(_table().iloc[:1], tmp_path, "t", "second")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.md", "t.tex"]
    assert len(pd.read_csv(tmp_path / "t.csv")) == 1
    assert "second" in (tmp_path / "t.md").read_text(encoding="utf-8")


def test_missing_section() -> None:
    assert missing_section(pd.DataFrame(columns=["env", "rung", "seed"])) == "No missing cells."
    text = missing_section(pd.DataFrame([{"env": "Ant-v4", "rung": "F", "seed": 2},
                                         {"env": None, "rung": "F-blind", "seed": 0}]))
    assert text.splitlines()[0] == "Missing cells (2):"
    assert "- env=Ant-v4, rung=F, seed=2" in text
    assert "- env=null, rung=F-blind, seed=0" in text


def test_write_report(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_path = tmp_path / "report" / "figures" / "dose.png"
    fig_path.parent.mkdir(parents=True)
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    fig.savefig(fig_path)
    plt.close(fig)
    missing = pd.DataFrame([{"env": "Ant-v4", "rung": "F", "seed": 2}])
    sections = [
        table_section("Prediction <Act 1>", _table(), missing, caption="**Table 1** zoh_skill",
                      figures=[fig_path]),
        Section("Notes", "Plain text & more.\n\n- one\n- two"),
    ]
    paths = write_report(tmp_path / "report", sections, title="asyncwm report")
    md = paths["md"].read_text(encoding="utf-8")
    assert md.startswith("# asyncwm report\n")
    assert "## Prediction <Act 1>" in md
    assert "| Ant-v4 | slow_tier | 2.484 |" in md
    assert "- env=Ant-v4, rung=F, seed=2" in md
    assert "![dose](figures/dose.png)" in md
    page = paths["html"].read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>")
    assert "<h2>Prediction &lt;Act 1&gt;</h2>" in page
    assert page.count("<table>") == 1
    assert "<th>A-ZOH</th>" in page and '<td class="num">2.484</td>' in page
    assert "<td>a&amp;b%#</td>" in page
    assert "<strong>Table 1</strong>" in page
    assert "<li>env=Ant-v4, rung=F, seed=2</li>" in page
    assert "data:image/png;base64," in page
    assert "<p>Plain text &amp; more.</p>" in page
    assert sorted(p.name for p in (tmp_path / "report").iterdir()) == [
        "figures", "report.html", "report.md"]


def test_verdict_cells_carry_their_verdict_class(tmp_path: Path) -> None:
    """A data cell that is a verdict word alone is coloured by its class; other cells, headers and a
    word inside a longer text are not."""
    table = pd.DataFrame({"prediction": ["a", "b", "c", "d"], "verdict": ["holds", "fails", "undecided", "not run"],
                          "reason": ["it holds here", "x", "y", "z"], "n": [3, 3, 1, 0]})
    page = write_report(tmp_path, [table_section("Verdicts", table)])["html"].read_text(encoding="utf-8")
    for word, cls in (("holds", "v-holds"), ("fails", "v-fails"), ("undecided", "v-undecided"),
                      ("not run", "v-not-run")):
        assert f'<td class="verdict {cls}">{word}</td>' in page and f"td.{cls}{{" in page
    assert "<td>it holds here</td>" in page and "<th>verdict</th>" in page and page.count('class="verdict ') == 4


HOSTILE = "![x](/etc/passwd) <img src=\"/etc/passwd\"> `rm -rf` a|b **bold**\n![y](../secret.png)"


def _png(path: Path, marker: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + marker)
    return path


def test_md_text_makes_markup_literal() -> None:
    assert md_text("![x](/p) <b> `c` a|b\nc") == r"\!\[x\](/p) \<b\> \`c\` a\|b c"
    assert "\n" not in md_text("a\r\nb\u2028c")


def test_budget_values_are_literal_text(tmp_path: Path) -> None:
    import base64

    secret = _png(tmp_path / "secret.png", b"TOP-SECRET")
    report_dir = tmp_path / "report"
    profile = {"name": "smoke", "act1": {"note": HOSTILE, "envs": ["Ant-v4"]}, "seeds": [0]}
    paper = {"name": "paper", "act1": {"note": "plain", "envs": ["Ant-v4"]}, "seeds": [0, 1, 2]}
    section = budget_section(profile, paper)
    paths = write_report(report_dir, [section])
    md = paths["md"].read_text(encoding="utf-8")
    budget_lines = [line for line in md.splitlines() if line.startswith("| `act1.note`")]
    assert budget_lines == [r'| `act1.note` | \!\[x\](/etc/passwd) \<img src="/etc/passwd"\> \`rm -rf\` a\|b '
                            r"\*\*bold\*\* \!\[y\](../secret.png) | plain |"]
    assert r"| `seeds` | \[0\] | \[0, 1, 2\] |" in md
    assert not any(line.startswith("![") for line in md.splitlines())
    page = paths["html"].read_text(encoding="utf-8")
    assert "<img" not in page and "<strong>" not in page
    assert ("<td>![x](/etc/passwd) &lt;img src=&quot;/etc/passwd&quot;&gt; `rm -rf` a|b **bold** "
            "![y](../secret.png)</td>") in page
    assert base64.b64encode(secret.read_bytes()).decode()[:16] not in page


def test_html_embeds_only_files_inside_the_report_folder(tmp_path: Path) -> None:
    import base64

    report_dir = tmp_path / "report"
    inside = _png(report_dir / "figures" / "ok.png", b"INSIDE")
    outside = _png(tmp_path / "outside.png", b"OUTSIDE")
    link = report_dir / "figures" / "link.png"
    link.symlink_to(outside)
    sneaky = report_dir / "figures" / ".." / ".." / "outside.png"
    sections = [Section("Figures", "text", figures=[inside, outside, link, sneaky]),
                Section("Body", f"![abs]({outside})\n\n![rel](../outside.png)")]
    page = write_report(report_dir, sections)["html"].read_text(encoding="utf-8")
    assert page.count("data:image/png;base64,") == 1
    assert base64.b64encode(inside.read_bytes()).decode() in page
    assert page.count("not embedded: outside the report folder") == 5
    assert str(outside) not in page.replace("[figure abs", "")  # never linked either


def test_budgets_are_one_line_and_a_fold(tmp_path: Path) -> None:
    section = budget_section({"name": "smoke", "seeds": [0], "train": {"epochs": 1, "lr": 1e-3}},
                             {"name": "paper", "seeds": [0, 1, 2], "train": {"epochs": 100, "lr": 1e-3}})
    assert "in 2 fields" in section.body and "|" not in section.body
    assert [f.summary for f in section.folds] == ["2 fields differ from `paper`"]
    page = write_report(tmp_path, [section])["html"].read_text(encoding="utf-8")
    assert "<summary>2 fields differ from <code>paper</code></summary>" in page
    assert "<td><code>train.epochs</code></td>" in page and "`" not in page


def test_missing_cells_are_counted_per_stage_and_folded(tmp_path: Path) -> None:
    from analysis.report import missing_fold

    missing = pd.DataFrame({"stage": ["control"] * 150 + ["reference_control"] * 2, "eval_seed": range(152)})
    fold = missing_fold(missing, where="tables/x_missing.csv")
    assert fold.summary == "Missing cells: 152 (control: 150, reference\\_control: 2)"
    assert fold.body.count("\n- ") == 100 and fold.body.endswith("... and 52 more in tables/x_missing.csv.")
    section = table_section("T", _table(), missing)
    page = write_report(tmp_path, [section])["html"].read_text(encoding="utf-8")
    assert page.count("<details>") == 1 and "<summary>Missing cells: 152 (control: 150, reference_control: 2)" in page
    assert "No missing cells." in table_section("T", _table(), missing.iloc[:0]).body


def test_latex_wraps_long_text_and_scales_a_wide_table() -> None:
    from analysis.render import to_latex

    narrow = to_latex(pd.DataFrame({"protocol": ["cutoff"], "delta": [0.5]}))
    assert r"\begin{tabular}{lr}" in narrow and "resizebox" not in narrow
    reason = "interval above 0 and equivalent to nothing in particular, said at some length here"
    wide = to_latex(pd.DataFrame({"prediction": ["Act 3 P1: ttr helps under causal jitter"], "reason": [reason],
                                  **{f"v{i}": [float(i)] for i in range(8)}}))
    assert r"\begin{tabular}{p{3cm}p{5.5cm}rrrrrrrr}" in wide             # 8.5 + 8 x 1.5 cm > 16 cm
    assert wide.index(r"\resizebox{\linewidth}{!}{%") < wide.index(r"\begin{tabular}") < wide.index(r"\end{tabular}") \
        < wide.rindex("}\n\\end{table}")


def test_counts_made_float_by_nan_print_as_integers() -> None:
    df = pd.DataFrame({"delta": [1.0, 2.5], "n": [3.0, math.nan], "gate_n": [54.0, 2.0], "nx": [1.0, 2.0]})
    md = to_markdown(df)
    assert "| 1.000 | 3 | 54 | 1.000 |" in md and "| 2.500 | — | 2 | 2.000 |" in md
