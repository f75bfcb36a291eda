"""Tables as CSV (full precision), GitHub Markdown and LaTeX (booktabs), written atomically; Markdown escaping.

Markdown/LaTeX cells: floats to 4 significant digits (fixed for 1e-4 <= |x| < 1e6, else ``1.234e-05``),
integers plain, NaN/None "—" (Markdown) or "---" (LaTeX). :func:`md_text` makes any text literal in Markdown.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from store.atomic import atomic_write_text

MD_NA = "—"
TEX_NA = "---"
SIG_DIGITS = 4

_TEX_ESCAPES = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "#": r"\#", "_": r"\_",
    "$": r"\$", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
    # the default (OT1) font encoding prints < and > as other glyphs; symbols the tables' text uses, as math
    "<": r"\textless{}", ">": r"\textgreater{}", "Δ": r"$\Delta$", "−": r"$-$", "→": r"$\to$", "±": r"$\pm$",
    "×": r"$\times$", "‖": r"$\|$", "≥": r"$\geq$", "≤": r"$\leq$",
}
_TEX_SPANS = re.compile(r"`([^`]+)`|\+-")   # a Markdown code span, or the tables' ASCII "+-"


#: Markdown (CommonMark/GFM) characters that could start markup inside a line: code, emphasis, links and
#: images, raw HTML, entities, strikethrough, table cells, backslash escapes.
_MD_SPECIALS = re.compile(r"([\\`*_\[\]<>!&~|#])")


def md_text(text: object) -> str:
    """``text`` as literal Markdown on one line: specials backslash-escaped, line breaks and controls → space."""
    flat = re.sub(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]+", " ", str(text))
    return _MD_SPECIALS.sub(r"\\\1", flat)


def md_code(text: object) -> str:
    """``text`` as a Markdown code span when it is a plain identifier-like string, else :func:`md_text`."""
    plain = str(text)
    return f"`{plain}`" if re.fullmatch(r"[A-Za-z0-9_.\-/:=,+ ]+", plain) else md_text(plain)


def _is_na(v: Any) -> bool:
    if v is None or v is pd.NA or v is pd.NaT:
        return True
    return isinstance(v, (float, np.floating)) and math.isnan(float(v))


def format_value(v: Any, na: str = MD_NA, sig: int = SIG_DIGITS) -> str:
    """One cell as text: floats to ``sig`` significant digits, ints plain, NaN/None → ``na``."""
    if _is_na(v):
        return na
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        if x == 0.0:
            return "0"
        e = math.floor(math.log10(abs(x)))
        if -4 <= e < 6:
            return f"{x:.{max(0, sig - 1 - e)}f}"
        return f"{x:.{sig - 1}e}"
    return str(v)


#: Count columns besides ``n`` and ``*_n`` (the fine-tuning table's selection counts).
COUNT_COLUMNS = frozenset({"runs", "runs_tf", "base_kept", "base_kept_tf", "both_base_kept"})


def _is_count(name: object, column: pd.Series) -> bool:
    """A count column (``n``, ``*_n``, `COUNT_COLUMNS`) that NaNs made float: its values print as integers."""
    name = str(name)
    if not (name == "n" or name.endswith("_n") or name in COUNT_COLUMNS) or not pd.api.types.is_float_dtype(column):
        return False
    values = column.dropna().to_numpy(dtype=float)
    return bool(np.all(np.isfinite(values) & (values == np.round(values))))


def _cells(df: pd.DataFrame, na: str) -> list[list[str]]:
    """Formatted cell text, shape (rows, cols)."""
    cols = [[v if _is_na(v) else int(v) for v in df[c]] if _is_count(c, df[c]) else df[c].tolist()
            for c in df.columns]
    return [[format_value(v, na) for v in row] for row in zip(*cols, strict=True)] if cols else []


def _numeric(s: pd.Series) -> bool:
    return pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)


def to_markdown(df: pd.DataFrame) -> str:
    """GitHub pipe table (numeric columns right-aligned); ``|`` in cells is escaped."""
    def esc(s: str) -> str:
        return s.replace("|", r"\|").replace("\n", " ")

    header = "| " + " | ".join(esc(str(c)) for c in df.columns) + " |"
    align = "|" + "|".join("---:" if _numeric(df[c]) else "---" for c in df.columns) + "|"
    body = ["| " + " | ".join(esc(x) for x in row) + " |" for row in _cells(df, MD_NA)]
    return "\n".join([header, align, *body])


def tex_escape(s: str) -> str:
    """Escape LaTeX specials (``\\ & % # _ $ { } ~ ^ < >``), write the few Unicode symbols the tables use as
    math, ``+-`` as ``$\pm$`` and a Markdown code span `` `x` `` as ``\texttt{x}``."""
    def plain(text: str) -> str:
        return "".join(_TEX_ESCAPES.get(ch, ch) for ch in text)

    out, at = [], 0
    for m in _TEX_SPANS.finditer(s):
        out.append(plain(s[at:m.start()]))
        out.append(rf"\texttt{{{plain(m.group(1))}}}" if m.group(1) is not None else r"$\pm$")
        at = m.end()
    return "".join(out) + plain(s[at:])


TEX_LINE_CM = 16.0   # a LaTeX table estimated wider (p-columns as set, 1.5 cm for any other) is scaled to the line


def _tex_column(column: pd.Series) -> str:
    """``r`` for numbers; ``l`` for short text; a wrapping paragraph column for long text (a reason, a name)."""
    if _numeric(column):
        return "r"
    longest = max((len(str(v)) for v in column), default=0)
    return "p{5.5cm}" if longest > 60 else ("p{3cm}" if longest > 24 else "l")


def to_latex(df: pd.DataFrame, caption: str = "", label: str | None = None) -> str:
    """A ``table`` float around a booktabs ``tabular`` (needs ``\\usepackage{booktabs}``; a table estimated wider
    than `TEX_LINE_CM` is scaled to the line width, which needs ``\\usepackage{graphicx}``)."""
    columns = [_tex_column(df[c]) for c in df.columns]
    spec = "".join(columns)
    wide = sum(float(c[2:-3]) if c.startswith("p{") else 1.5 for c in columns) > TEX_LINE_CM
    lines = [r"\begin{table}[ht]", r"\centering"]
    if caption:
        lines.append(rf"\caption{{{tex_escape(caption)}}}")
    if label:
        lines.append(rf"\label{{{label}}}")
    lines += [r"\resizebox{\linewidth}{!}{%"] if wide else []
    lines += [rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
              " & ".join(tex_escape(str(c)) for c in df.columns) + r" \\", r"\midrule"]
    lines += [" & ".join(tex_escape(x) for x in row) + r" \\" for row in _cells(df, TEX_NA)]
    lines += [r"\bottomrule", r"\end{tabular}"] + (["}"] if wide else []) + [r"\end{table}"]
    return "\n".join(lines)


def write_table(df: pd.DataFrame, out_dir: Path | str, name: str, caption: str,
                shown: pd.DataFrame | None = None) -> dict[str, Path]:
    """Write ``NAME.csv`` (full precision, NaN empty), ``NAME.md`` and ``NAME.tex`` in ``out_dir``; the
    Markdown and LaTeX of ``shown`` when given (a table laid out for reading), the CSV always of ``df``.

    Returns ``{"csv": path, "md": path, "tex": path}``. Each file is replaced atomically.
    """
    out, view = Path(out_dir), df if shown is None else shown
    md = (f"**{caption}**\n\n" if caption else "") + to_markdown(view) + "\n"
    return {
        "csv": atomic_write_text(out / f"{name}.csv", df.to_csv(index=False)),
        "md": atomic_write_text(out / f"{name}.md", md),
        "tex": atomic_write_text(out / f"{name}.tex",
                                 to_latex(view, caption, label=f"tab:{name}") + "\n"),
    }


def missing_section(missing_df: pd.DataFrame) -> str:
    """Markdown bullet list of missing cells (``col=value, ...``), or ``"No missing cells."``."""
    if missing_df is None or len(missing_df) == 0:
        return "No missing cells."
    cols = list(missing_df.columns)
    rows: Iterable = zip(*(missing_df[c].tolist() for c in cols), strict=True)
    items = [", ".join(f"{c}={format_value(v, 'null')}" for c, v in zip(cols, row, strict=True))
             for row in rows]
    return f"Missing cells ({len(items)}):\n\n" + "\n".join(f"- {it}" for it in items)
