"""Published numbers beside ours: a reference CSV keyed like one of the report's tables, compared cell by cell.

A reference CSV holds the key columns of one report table (:data:`KEYS`) and a subset of its value columns.
`load_reference` reads one, `compare` finds its table among the built ones and gives, per reference row: ours,
theirs and the difference for each value; for a contrast with half-widths on both sides whether the intervals
overlap; whether the contrast's sign agrees; and, where the table has a ``target``, values as fractions of it.
Every problem (unreadable file, unknown columns, unknown key values, repeated keys) is a :class:`ReferenceError`
naming it.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.render import write_table
from analysis.report import Section, table_section
from analysis.tables import POOLED, norm_value
from jobs.names import CELL_VALUES, PROTOCOLS, RUNGS

#: The key columns of each report table a reference can be matched to.
KEYS: dict[str, tuple[str, ...]] = {
    "act1_prediction": ("protocol", "env", "schedule"),
    "act1_horizon": ("protocol", "schedule", "horizon"),
    "act2_control": ("env", "schedule"),
    "act3_probe": ("protocol", "world", "schedule"),
    "finetune": ("metric", "protocol", "arm", "env"),
}
VOCABULARY: dict[str, tuple[str, ...]] = {**CELL_VALUES, "protocol": PROTOCOLS}
MAX_REFERENCE_BYTES = 5_000_000


class ReferenceError(ValueError):
    """A reference CSV that cannot be compared with the report; the message names the file and the problem."""


@dataclass(frozen=True)
class Reference:
    path: Path
    frame: pd.DataFrame          # every cell as text, as read


@dataclass(frozen=True)
class Comparison:
    reference: Reference
    table: str                   # the report table it was matched to
    frame: pd.DataFrame          # keys, then per value: ours, theirs, difference (and overlap / sign / fractions)
    ignored: tuple[str, ...] = ()   # text columns of the table the reference repeats (e.g. gate_flag): not compared

    def summary(self) -> str:
        """One line for the terminal: what was laid beside what."""
        inside = int((self.frame["in_report"] == "yes").sum()) if len(self.frame) else 0
        skipped = f"; text columns not compared: {', '.join(self.ignored)}" if self.ignored else ""
        return (f"reference {self.reference.path.name}: {len(self.frame)} rows beside {self.table} "
                f"({inside} of them in this report){skipped}")


#: Key columns whose tables have pooled rows (``pooled`` is an allowed value there).
POOLABLE = ("env", "schedule")


def load_reference(path: Path | str) -> Reference:
    """Read a reference CSV (header row, then one row per table cell)."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_REFERENCE_BYTES:
            raise ReferenceError(f"reference {path}: larger than {MAX_REFERENCE_BYTES} bytes")
        frame = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except ReferenceError:
        raise
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise ReferenceError(f"reference {path}: cannot read it as CSV ({exc})") from None
    lines = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8", errors="replace"))))
    header = lines[0] if lines else []
    names = [c.strip() for c in header]
    repeated = sorted({c for c in names if names.count(c) > 1})
    if repeated:
        raise ReferenceError(f"reference {path}: repeated columns {repeated}")
    # pandas would take a row with one field too many as an index column and shift every value by one
    uneven = [(i + 1, len(row)) for i, row in enumerate(lines) if row and len(row) != len(header)]
    if uneven:
        line, n = uneven[0]
        raise ReferenceError(f"reference {path}: line {line} has {n} fields, the header {len(header)}")
    if frame.empty:
        raise ReferenceError(f"reference {path}: no rows under the header")
    frame.columns = names
    return Reference(path, frame.map(str.strip))


def match_table(ref: Reference, tables: Mapping[str, pd.DataFrame]) -> str:
    """The name of the one report table ``ref`` is keyed like, whose value columns hold all of ``ref``'s others."""
    cols = list(ref.frame.columns)
    keys_of = {name: keys_in(name, tables) for name in KEYS}
    keyed = sorted((name for name, keys in keys_of.items() if set(keys) <= set(cols)), key=lambda n: -len(keys_of[n]))
    if not keyed:
        known = "; ".join(f"{name}: {', '.join(keys)}" for name, keys in KEYS.items())
        raise ReferenceError(f"reference {ref.path}: its columns {cols} hold the key columns of no report table "
                             f"(tables and their keys: {known})")
    name = keyed[0]
    keys = keys_of[name]
    if name not in tables:
        raise ReferenceError(f"reference {ref.path}: keyed like table {name}, which is not in this report "
                             f"(its study is not planned)")
    values = [c for c in tables[name].columns if c not in keys and not _is_text(tables[name][c])]
    unknown = [c for c in cols if c not in keys and c not in values and c not in tables[name].columns]
    if unknown:
        raise ReferenceError(f"reference {ref.path}: unknown columns {unknown} for table {name} (keys "
                             f"{', '.join(keys)}); allowed value columns: {', '.join(values)}")
    if not [c for c in cols if c in values]:   # keys alone, or only text columns (which are not compared)
        raise ReferenceError(f"reference {ref.path}: no value columns for table {name}; allowed: {', '.join(values)}")
    return name


def keys_in(name: str, tables: Mapping[str, pd.DataFrame]) -> tuple[str, ...]:
    """The key columns of table ``name``: those of :data:`KEYS` it has (all of them when it is not built)."""
    return tuple(k for k in KEYS[name] if name not in tables or k in tables[name].columns)


def _is_text(column: pd.Series) -> bool:
    return any(isinstance(v, str) for v in column.dropna())


def _key_text(v) -> str:
    """A key cell as text, numbers canonical (``50.0`` and ``50`` are the same horizon)."""
    if isinstance(v, str) and (number := _float(v)) is not None and math.isfinite(number):
        v = number
    v = norm_value(v)
    return "" if v is None else str(v)


def _natural(values: set[str]) -> list[str]:
    """Numbers in numeric order first, then words in alphabetical order."""
    return sorted(values, key=lambda t: (0, _float(t), "") if _float(t) is not None else (1, 0.0, t))


def _numbers(ref: Reference, col: str) -> np.ndarray:
    text = ref.frame[col]
    bad = [t for t in text if t and _float(t) is None]
    if bad:
        raise ReferenceError(f"reference {ref.path}: column {col} holds values that are not numbers: {bad[:5]}")
    return np.array([_float(t) if t else math.nan for t in text], dtype=float)


def _float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _contrasts(columns: list[str]) -> dict[str, str]:
    """{contrast column: its half-width column} among ``columns``."""
    out = {"delta": "half_width"} if "delta" in columns and "half_width" in columns else {}
    out.update({c: f"{c}_half_width" for c in columns if f"{c}_half_width" in columns and f"{c}_n" in columns})
    return out


def compare(ref: Reference, tables: Mapping[str, pd.DataFrame]) -> Comparison:
    """Match ``ref`` to its table and lay both side by side (rows in the reference's order)."""
    name = match_table(ref, tables)
    ours, keys = tables[name], list(keys_in(name, tables))
    our_keys = [tuple(_key_text(v) for v in row) for row in ours[keys].itertuples(index=False)]
    ref_frame = ref.frame.copy()
    for i, col in enumerate(keys):
        ref_frame[col] = [_key_text(v) for v in ref_frame[col]]
        allowed = ({_key_text(v) for v in VOCABULARY.get(col, ())} | ({POOLED} if col in POOLABLE else set())
                   | {k[i] for k in our_keys})
        unknown = sorted(set(ref_frame[col]) - allowed)
        if unknown:
            raise ReferenceError(f"reference {ref.path}: unknown {col} values {unknown}; allowed: "
                                 f"{', '.join(_natural(allowed))}")
    ref_keys = [tuple(row) for row in ref_frame[keys].itertuples(index=False)]
    repeated = sorted({k for k in ref_keys if ref_keys.count(k) > 1})
    if repeated:
        raise ReferenceError(f"reference {ref.path}: repeated rows for keys {repeated[:5]}")
    position = {k: i for i, k in enumerate(our_keys)}
    at = [position.get(k) for k in ref_keys]

    def our(col: str) -> np.ndarray:
        values = pd.to_numeric(ours[col], errors="coerce").to_numpy(dtype=float)
        return np.array([values[i] if i is not None else math.nan for i in at], dtype=float)

    ignored = tuple(c for c in ref.frame.columns if c not in keys and c in ours.columns and _is_text(ours[c]))
    value_cols = [c for c in ref.frame.columns if c not in keys and c not in ignored]
    theirs = {c: _numbers(ref, c) for c in value_cols}
    out = ref_frame[keys].copy()
    out.insert(len(keys), "in_report", ["yes" if i is not None else "no" for i in at])
    contrasts = _contrasts(list(ours.columns))
    has_target = "target" in ours.columns
    for col in value_cols:
        mine = our(col)
        out[col] = mine
        out[f"{col}_ref"] = theirs[col]
        out[f"{col}_diff"] = mine - theirs[col]
        if col in contrasts:
            out[f"{col}_sign_agrees"] = [_yes(np.sign(a) == np.sign(b), a, b) if a and b else ""   # 0: no sign
                                         for a, b in zip(mine, theirs[col], strict=True)]
            hw = contrasts[col]
            if hw in theirs:
                gap, room = np.abs(mine - theirs[col]), our(hw) + theirs[hw]
                out[f"{col}_overlap"] = [_yes(g <= r, g, r) for g, r in zip(gap, room, strict=True)]
        if has_target and (col in RUNGS or col in contrasts):
            their_target = theirs["target"] if "target" in theirs else our("target")
            out[f"{col}_frac"] = _ratio(mine, our("target"))
            out[f"{col}_ref_frac"] = _ratio(theirs[col], their_target)
    return Comparison(ref, name, out.reset_index(drop=True), ignored)


def _yes(flag: bool, *values: float) -> str:
    return "" if any(math.isnan(v) for v in values) else ("yes" if flag else "no")


def _ratio(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(b) & (b != 0), a / np.where(b == 0, 1.0, b), math.nan)


def reference_sections(report_dir: Path, comparisons: list[Comparison], written: set[Path] | None = None) -> list[Section]:
    """Write each comparison to ``tables/<table>_vs_<file stem>.csv|md|tex`` (their paths added to `written`);
    one report section each."""
    sections = []
    for comp in comparisons:
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in comp.reference.path.stem)[:64]
        caption = (f"Reference {comp.reference.path.name} beside table {comp.table}: per value ours, the "
                   "reference (_ref) and ours - reference (_diff); _sign_agrees: the contrast has the same sign; "
                   "_overlap: the two 95% intervals overlap (where both give a half-width); _frac: as a fraction "
                   "of the target (the reference's own target where it gives one); in_report: the cell is in "
                   "this report.")
        paths = write_table(comp.frame, report_dir / "tables", f"{comp.table}_vs_{stem}", caption)
        if written is not None:
            written.update(paths.values())
        sections.append(table_section(f"Reference — {comp.reference.path.name} vs {comp.table}", comp.frame,
                                      None, caption))
    return sections
