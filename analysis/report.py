"""``report.md`` and a self-contained ``report.html`` from sections.

The HTML comes from a small converter of the Markdown the report uses (headings, pipe tables, ``- `` lists,
``**bold**``, backslash escapes, image lines, paragraphs). Figures are embedded as data URIs, and only
files inside the report folder are ever read. User-provided text (profile values) is escaped.
"""

from __future__ import annotations

import base64
import html
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from analysis.render import md_code, md_text, missing_section, to_markdown
from store.atomic import atomic_write_text

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}
_IMG_RE = re.compile(r"^!\[(?P<alt>[^\]]*)\]\((?P<src>[^)]+)\)$")
_ESCAPED = re.compile(r"\\([!-/:-@\[-`{-~])")    # a backslash escape of an ASCII punctuation character
_HELD = re.compile(r"\x00(\d+)\x00")
_CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;"
        "padding:.25em .6em}th{background:#eee}td.num{text-align:right}img{max-width:100%}")


@dataclass(frozen=True)
class Section:
    """One report section: a title, a Markdown body and figure paths (shown after the body)."""

    title: str
    body: str
    figures: Sequence[Path | str] = field(default_factory=tuple)


def table_section(title: str, table: pd.DataFrame, missing: pd.DataFrame | None = None,
                  caption: str = "", figures: Sequence[Path | str] = ()) -> Section:
    """A :class:`Section` whose body is ``caption``, the table's Markdown and its missing cells."""
    parts = [caption] if caption else []
    parts.append(to_markdown(table))
    if missing is not None:
        parts.append(missing_section(missing))
    return Section(title=title, body="\n\n".join(parts), figures=tuple(figures))


def _leaves(tree: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in tree.items():
        if isinstance(v, Mapping):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def budget_section(profile: Mapping[str, Any], paper: Mapping[str, Any]) -> Section:
    """Every field of the ``profile`` tree that differs from the ``paper`` tree, side by side (escaped)."""
    ref = dict(_leaves(paper))
    diff = [(k, v, ref.get(k)) for k, v in _leaves(profile) if k != "name" and ref.get(k) != v]
    if not diff:
        return Section("Budgets", "This report uses the paper profile's budgets.")
    rows = "\n".join(f"| {md_code(k)} | {md_text(v)} | {md_text(p)} |" for k, v, p in diff)
    return Section("Budgets", f"Profile {md_code(profile.get('name'))} differs from the paper profile in these "
                   "fields (budgets shrunk to fit this machine, or execution settings):\n\n"
                   f"| field | this profile | paper |\n|---|---|---|\n{rows}")


def _rel(path: Path, base: Path) -> str:
    try:
        return Path(os.path.relpath(Path(path).resolve(), base.resolve())).as_posix()
    except ValueError:  # different drive
        return Path(path).as_posix()


def render_markdown(sections: Sequence[Section], report_dir: Path, title: str) -> str:
    """The report as Markdown; figure links are relative to ``report_dir``."""
    out = [f"# {title}", ""]
    for s in sections:
        out += [f"## {s.title}", "", s.body.strip(), ""]
        for fig in s.figures:
            out += [f"![{Path(fig).stem}]({_rel(Path(fig), report_dir)})", ""]
    return "\n".join(out).rstrip() + "\n"


def _split_row(line: str) -> list[str]:
    cells = re.split(r"(?<!\\)\|", line.strip().strip("|"))
    return [c.strip().replace(r"\|", "|") for c in cells]


def _inline(text: str) -> str:
    """Inline Markdown as HTML: backslash-escaped characters literal, ``**bold**`` bold, the rest escaped."""
    held = _ESCAPED.sub(lambda m: f"\x00{ord(m[1])}\x00", text.replace("\x00", ""))
    bold = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", html.escape(held))
    return _HELD.sub(lambda m: html.escape(chr(int(m[1]))), bold)


def _table_html(lines: list[str]) -> str:
    header = _split_row(lines[0])
    is_sep = len(lines) > 1 and set(lines[1].replace("|", "").strip()) <= set("-: ")
    align = [c.endswith(":") for c in _split_row(lines[1])] if is_sep else [False] * len(header)
    body = lines[2:] if is_sep else lines[1:]
    out = ["<table>", "<thead><tr>" + "".join(f"<th>{_inline(h)}</th>" for h in header)
           + "</tr></thead>", "<tbody>"]
    for line in body:
        cells = _split_row(line)
        out.append("<tr>" + "".join(
            f'<td class="num">{_inline(c)}</td>' if i < len(align) and align[i]
            else f"<td>{_inline(c)}</td>" for i, c in enumerate(cells)) + "</tr>")
    out += ["</tbody>", "</table>"]
    return "\n".join(out)


def _img_html(alt: str, src: str, report_dir: Path) -> str:
    """An embedded figure; a path that resolves outside ``report_dir`` (links included) is never read."""
    path = (report_dir / src).resolve()
    if not path.is_relative_to(report_dir.resolve()):
        return f"<p>{html.escape(f'[figure {alt} not embedded: outside the report folder]')}</p>"
    mime = _MIME.get(path.suffix.lower())
    if mime and path.is_file():
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        src = f"data:{mime};base64,{data}"
    return f'<figure><img alt="{html.escape(alt)}" src="{html.escape(src)}"></figure>'


def markdown_to_html(md: str, report_dir: Path, title: str) -> str:
    """Convert the Markdown subset the report uses into a standalone HTML page."""
    lines = md.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i].rstrip()
        if not line.strip():
            i += 1
            continue
        if m := re.match(r"^(#{1,6})\s+(.*)$", line):
            level = len(m.group(1))
            out.append(f"<h{level}>{_inline(m.group(2))}</h{level}>")
            i += 1
        elif line.lstrip().startswith("|"):
            block = []
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                block.append(lines[i])
                i += 1
            out.append(_table_html(block))
        elif line.startswith("- "):
            items = []
            while i < len(lines) and lines[i].startswith("- "):
                items.append(f"<li>{_inline(lines[i][2:])}</li>")
                i += 1
            out.append("<ul>\n" + "\n".join(items) + "\n</ul>")
        elif m := _IMG_RE.match(line.strip()):
            out.append(_img_html(m.group("alt"), m.group("src"), report_dir))
            i += 1
        else:
            para = [line.strip()]
            i += 1
            while i < len(lines) and lines[i].strip() and not re.match(
                    r"^(#{1,6}\s|\||- |!\[)", lines[i].lstrip()):
                para.append(lines[i].strip())
                i += 1
            out.append(f"<p>{_inline(' '.join(para))}</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            + "\n".join(out) + "\n</body>\n</html>\n")


def write_report(report_dir: Path | str, sections: Sequence[Section],
                 title: str = "asyncwm report") -> dict[str, Path]:
    """Write ``report.md`` and ``report.html`` into ``report_dir`` (atomically).

    Returns ``{"md": path, "html": path}``.
    """
    rd = Path(report_dir)
    rd.mkdir(parents=True, exist_ok=True)
    md = render_markdown(sections, rd, title)
    return {
        "md": atomic_write_text(rd / "report.md", md),
        "html": atomic_write_text(rd / "report.html", markdown_to_html(md, rd, title)),
    }
