"""``report.md`` and a self-contained ``report.html`` from sections.

A :class:`Section` holds Markdown (CommonMark + pipe tables); the HTML page renders it with markdown-it-py (raw
HTML in the Markdown is escaped, never passed through) into the jinja2 template ``templates/report.html.j2``.
Figures are embedded as data URIs, and only files inside the report folder are ever read; a figure or
Markdown image outside it is replaced by a note. Folds (``<details>``) hold long parts: missing cells, budgets,
and in the HTML each long cell of a table column named in ``FOLDED_COLUMNS`` (a verdict's reason: its first clause
shows, the whole text opens below it; ``report.md`` and the CSV keep the text whole).
"""

from __future__ import annotations

import base64
import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import pandas as pd
from jinja2 import Environment, FileSystemLoader, select_autoescape
from markdown_it import MarkdownIt
from markupsafe import Markup, escape

from analysis.render import md_code, md_text, missing_section, to_markdown
from store.atomic import atomic_write_text

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}
TEMPLATE = "report.html.j2"
MISSING_SHOWN = 100   # missing cells listed in a fold; the rest are counted (all of them are in the table's CSV)


class Fold(NamedTuple):
    """A folded part of a section: a one-line Markdown summary and a Markdown body."""

    summary: str
    body: str


@dataclass(frozen=True)
class Section:
    """One report section: a title, a Markdown body, figure paths, notes and folds (shown in that order)."""

    title: str
    body: str
    figures: Sequence[Path | str] = field(default_factory=tuple)
    notes: Sequence[str] = field(default_factory=tuple)     # one-line Markdown notes (e.g. a skipped figure)
    folds: Sequence[Fold] = field(default_factory=tuple)
    captions: Mapping[str, str] = field(default_factory=dict)   # figure file stem -> caption (else the stem)
    after: str = ""   # Markdown shown after the figures (a section that leads with its figure: the table below it)


def missing_fold(missing: pd.DataFrame, shown: int = MISSING_SHOWN, where: str = "") -> Fold | None:
    """Missing cells as a fold: counts per stage (when the frame has one) and the first ``shown`` cells."""
    if missing is None or not len(missing):
        return None
    counts = ""
    if "stage" in missing.columns:
        per = missing["stage"].astype(str).value_counts(sort=False)
        counts = " (" + ", ".join(f"{md_text(s)}: {n}" for s, n in per.items()) + ")"
    head = missing_section(missing.head(shown))
    rest = len(missing) - shown
    more = f"\n\n... and {rest} more{f' in {where}' if where else ''}." if rest > 0 else ""
    return Fold(f"Missing cells: {len(missing)}{counts}", head + more)


def table_section(title: str, table: pd.DataFrame, missing: pd.DataFrame | None = None, caption: str = "",
                  figures: Sequence[Path | str] = (), notes: Sequence[str] = (), where: str = "") -> Section:
    """A :class:`Section` with ``caption``, the table's Markdown and its missing cells folded away."""
    body = "\n\n".join([*([caption] if caption else []), to_markdown(table)])
    fold = missing_fold(missing, where=where) if missing is not None else None
    if missing is not None and fold is None:
        body += "\n\nNo missing cells."
    return Section(title, body, tuple(figures), tuple(notes), (fold,) if fold else ())


def pending_section(title: str, caption: str, missing: pd.DataFrame | None) -> Section:
    """A study without any result yet: its caption and a count, no list."""
    count = 0 if missing is None else len(missing)
    return Section(title, f"{caption}\n\nNo results yet: {count} planned cells have none.")


def _leaves(tree: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in tree.items():
        if isinstance(v, Mapping):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def budget_diff(profile: Mapping[str, Any], paper: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """(field, this profile's value, the paper's) for every field of ``profile`` that differs from ``paper``."""
    ref = dict(_leaves(paper))
    return [(k, v, ref.get(k)) for k, v in _leaves(profile) if k != "name" and ref.get(k) != v]


def profile_note(profile: Mapping[str, Any], paper: Mapping[str, Any]) -> str:
    """One Markdown paragraph for the top of the report saying at what budgets its verdicts were reached;
    "" for the paper's own budgets."""
    diff, name = budget_diff(profile, paper), md_code(profile.get("name"))
    if not diff:
        return ""
    smoke = (" The `smoke` profile exists to exercise the pipeline in minutes (a few optimizer steps per "
             "model): its numbers and verdicts say nothing about the method."
             if profile.get("name") == "smoke" else "")
    return (f"**Profile {name}:** {len(diff)} budget and setting fields differ from the paper profile (listed "
            f"under Budgets, at the end). These verdicts judge this run at these budgets; each study's own check "
            f"(Act 3's sensitivity check, Act 1's latched control, Act 2's planner check, the fine-tuning gate) says whether the models were good enough to "
            f"judge at all.{smoke}")


def _setting(value: Any) -> str:
    """A profile value as the YAML/JSON a user writes (``null``, ``[0, 1, 2]``, ``true``), not Python's repr."""
    return md_text(value if isinstance(value, str) else json.dumps(value))


def budget_section(profile: Mapping[str, Any], paper: Mapping[str, Any]) -> Section:
    """One line counting the fields of ``profile`` that differ from ``paper``; the fields side by side, folded."""
    diff = budget_diff(profile, paper)
    if not diff:
        return Section("Budgets", "This report uses the paper profile's budgets.")
    rows = "\n".join(f"| {md_code(k)} | {_setting(v)} | {_setting(p)} |" for k, v, p in diff)
    return Section("Budgets", f"Profile {md_code(profile.get('name'))} differs from the paper profile in "
                   f"{len(diff)} fields (budgets shrunk to fit this machine, or execution settings).",
                   folds=(Fold(f"{len(diff)} fields differ from `paper`",
                               f"| field | this profile | paper |\n|---|---|---|\n{rows}"),))


def _rel(path: Path, base: Path) -> str:
    try:
        return Path(os.path.relpath(Path(path).resolve(), base.resolve())).as_posix()
    except ValueError:  # different drive
        return Path(path).as_posix()


def render_markdown(sections: Sequence[Section], report_dir: Path, title: str) -> str:
    """The report as Markdown (folds as ``<details>``); figure links are relative to ``report_dir``."""
    out = [f"# {title}", ""]
    for s in sections:
        out += [f"## {s.title}", "", s.body.strip(), ""]
        for fig in s.figures:
            stem = Path(fig).stem
            out += [f"![{stem}]({_rel(Path(fig), report_dir)})", ""]
            if stem in s.captions:
                out += [f"*Figure {md_text(stem)}: {md_text(s.captions[stem])}*", ""]
        if s.after.strip():
            out += [s.after.strip(), ""]
        out += [f"*{note}*\n" for note in s.notes]
        for fold in s.folds:
            out += [f"<details><summary>{fold.summary}</summary>", "", fold.body.strip(), "", "</details>", ""]
    return "\n".join(out).rstrip() + "\n"


def embedded(alt: str, src: str | Path, report_dir: Path) -> dict[str, str]:
    """``{"alt", "src"}`` of an embedded figure, or ``{"note"}`` when ``src`` resolves (links included) outside
    ``report_dir`` or is no image file there; such a file is never read."""
    path = (report_dir / src).resolve()
    if not path.is_relative_to(report_dir.resolve()):
        return {"note": f"[figure {alt} not embedded: outside the report folder]"}
    mime = _MIME.get(path.suffix.lower())
    if not (mime and path.is_file()):
        return {"note": f"[figure {alt} not embedded: no image file]"}
    return {"alt": alt, "src": f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"}


VERDICT_CLASSES = {"holds": "v-holds", "fails": "v-fails", "undecided": "v-undecided", "not run": "v-not-run"}


FOLDED_COLUMNS = ("reason",)   # in the HTML, a longer cell of these columns opens from its first clause
FOLD_AT = 90                   # characters: a cell this long or shorter is shown whole
_UNESCAPE = re.compile(r"\\([\\`*_{}\[\]()#+\-.!|<>])")


def fold_summary(text: str, limit: int = FOLD_AT) -> str:
    """The plain-text first clause of a Markdown cell (up to the first ``;``), at most ``limit`` characters,
    ending in an ellipsis."""
    plain = _UNESCAPE.sub(r"\1", text).replace("`", "").replace("**", "")
    plain = " ".join(plain.split())
    head = plain.split("; ", 1)[0]
    head = head if len(head) <= limit else head[:limit].rstrip()
    return head + " …"


def _mark_folds(state) -> None:
    """A core rule: flags the cells (``td_open`` / ``td_close``) of the columns in ``FOLDED_COLUMNS`` whose text is
    longer than ``FOLD_AT``, with the summary shown when folded."""
    header: list[str] = []
    col, fold, in_head = 0, False, False
    tokens = state.tokens
    for i, token in enumerate(tokens):
        nxt = tokens[i + 1] if i + 1 < len(tokens) else None
        text = nxt.content.strip() if nxt is not None and nxt.type == "inline" else ""
        if token.type == "thead_open":
            header, in_head = [], True
        elif token.type == "thead_close":
            in_head = False
        elif token.type == "th_open" and in_head:
            header.append(text)
        elif token.type == "tr_open":
            col = 0
        elif token.type == "td_open":
            fold = col < len(header) and header[col] in FOLDED_COLUMNS and len(text) > FOLD_AT
            if fold:
                token.meta = {**(token.meta or {}), "fold": fold_summary(text)}
            col += 1
        elif token.type == "td_close" and fold:
            token.meta = {**(token.meta or {}), "fold": True}
            fold = False


def _cell_open(self, tokens, idx, options, env) -> str:
    """Table cells: right-aligned columns become ``class="num"`` (data) or plain (headers); a data cell
    that is a verdict word alone (holds, fails, undecided, not run) gets that verdict's class (colour); a
    folded cell (`_mark_folds`) opens a ``<details>`` whose summary is its first clause."""
    token = tokens[idx]
    right = (token.attrs or {}).pop("style", None) == "text-align:right"
    if right and token.type == "td_open":
        token.attrSet("class", "num")
    content = tokens[idx + 1].content.strip() if idx + 1 < len(tokens) and tokens[idx + 1].type == "inline" else ""
    if token.type == "td_open" and content in VERDICT_CLASSES:
        token.attrSet("class", f"verdict {VERDICT_CLASSES[content]}")
    summary = (token.meta or {}).get("fold")
    if summary:
        token.attrSet("class", "folded")
        return self.renderToken(tokens, idx, options, env) + f"<details><summary>{escape(summary)}</summary>"
    return self.renderToken(tokens, idx, options, env)


def _cell_close(self, tokens, idx, options, env) -> str:
    return ("</details>" if (tokens[idx].meta or {}).get("fold") else "") + self.renderToken(tokens, idx, options, env)


def _image(self, tokens, idx, options, env) -> str:
    token = tokens[idx]
    alt = "".join(child.content for child in token.children or [])
    fig = embedded(alt, str(token.attrGet("src") or ""), env["report_dir"])
    if "note" in fig:
        return str(escape(fig["note"]))
    return f'<img alt="{escape(fig["alt"])}" src="{fig["src"]}">'


def _markdown() -> MarkdownIt:
    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    for rule in ("th_open", "td_open"):
        md.add_render_rule(rule, _cell_open)
    md.add_render_rule("td_close", _cell_close)
    md.core.ruler.push("fold_cells", _mark_folds)
    md.add_render_rule("image", _image)
    return md


def render_html(sections: Sequence[Section], report_dir: Path, title: str) -> str:
    """The standalone HTML page (no external resource)."""
    md, env = _markdown(), {"report_dir": report_dir}
    jinja = Environment(loader=FileSystemLoader(Path(__file__).parent / "templates"),
                        autoescape=select_autoescape(default=True, default_for_string=True))
    view = [{"id": f"s{i}", "title": s.title, "body": Markup(md.render(s.body, env)),
             "after": Markup(md.render(s.after, env)) if s.after.strip() else "",
             "figures": [{**embedded(Path(f).stem, _rel(Path(f), report_dir), report_dir),
                          "caption": s.captions.get(Path(f).stem, "")} for f in s.figures],
             "notes": [Markup(md.renderInline(n, env)) for n in s.notes],
             "folds": [{"summary": Markup(md.renderInline(f.summary, env)), "body": Markup(md.render(f.body, env))}
                       for f in s.folds]}
            for i, s in enumerate(sections)]
    return jinja.get_template(TEMPLATE).render(title=title, sections=view)


def write_report(report_dir: Path | str, sections: Sequence[Section],
                 title: str = "asyncwm report") -> dict[str, Path]:
    """Write ``report.md`` and ``report.html`` into ``report_dir`` (atomically); returns ``{"md", "html"}`` paths."""
    rd = Path(report_dir)
    rd.mkdir(parents=True, exist_ok=True)
    return {"md": atomic_write_text(rd / "report.md", render_markdown(sections, rd, title)),
            "html": atomic_write_text(rd / "report.html", render_html(sections, rd, title))}


__all__ = ["FOLDED_COLUMNS", "Fold", "Section", "budget_diff", "budget_section", "embedded", "fold_summary",
           "missing_fold", "pending_section",
           "profile_note",
           "render_html", "render_markdown", "table_section", "write_report"]
