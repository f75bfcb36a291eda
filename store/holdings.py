"""What a root holds, told by its committed results alone (no manifest needed).

Every committed row carries its provenance (``profile``, ``config_hash``, ``code_version``), so a
root whose ``manifest.json`` is missing (written by a version before it, or results copied in)
still describes itself: :func:`holdings` counts the committed jobs per study and stage and the
profiles and config hashes that computed them. It reads three columns of each result file.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from store.layout import Layout
from store.results import committed_index, read_results


@dataclass
class Held:
    """The committed jobs of one study and stage: how many, and by which profiles / config hashes (job counts)."""

    results: int = 0
    profiles: Counter = field(default_factory=Counter)
    config_hashes: Counter = field(default_factory=Counter)


def holdings(layout: Layout) -> dict[tuple[str, str], Held]:
    """``{(study, stage): Held}`` of the committed results ({} when there are none); a job counts once,
    under the profile and config hash of its rows (a zero-row result: under neither)."""
    out: dict[tuple[str, str], Held] = {}
    for where in committed_index(layout).values():
        out.setdefault(where, Held()).results += 1
    df = read_results(layout, columns=["key", "study", "stage", "profile", "config_hash"]).drop_duplicates("key")
    for row in df.itertuples(index=False):
        if (held := out.get((row.study, row.stage))) is not None:
            held.profiles[_text(row.profile)] += 1
            held.config_hashes[_text(row.config_hash)] += 1
    return dict(sorted(out.items()))


def _text(value) -> str:
    return "?" if value is None or value != value else str(value)   # NaN / None: not recorded
