"""A root without a manifest: what it holds, told by its results' provenance, and which --profile to pass.

A root written before roots recorded ``manifest.json``, or results copied into a new folder, has no
record of the runs that filled it. Its committed rows still name their ``profile`` and
``config_hash`` (:mod:`store.holdings`), so the reading commands say per study and stage how many
jobs are committed and by which profile, whether each config hash is that profile as built in
(else its run passed ``--set`` values, which only a manifest records), and plan with the profile
most of its results name when no ``--profile`` is given, instead of the default profile whose
cells would all show pending.
"""

from __future__ import annotations

import logging
from collections import Counter
from functools import lru_cache

from configs import PROFILES
from orchestrator.config import ConfigError, config_hash, load_profile
from orchestrator.log import say


@lru_cache(maxsize=16)
def built_in_hash(profile: str) -> str | None:
    """The config hash of a built-in profile with no --set (None for a name that is no built-in profile)."""
    if profile not in PROFILES:
        return None
    try:
        return config_hash(load_profile(profile))
    except ConfigError:
        return None


def _hash_note(digest: str, profiles: Counter) -> str:
    for profile in profiles:
        if built_in_hash(profile) == digest:
            return f"= --profile {profile}"
    return "other --set values" if digest != "?" else "not recorded"


def holding_lines(held: dict) -> list[str]:
    """One line per study and stage: committed jobs, their profiles and config hashes (with job counts)."""
    lines = []
    for (study, stage), h in held.items():
        profiles = ", ".join(f"{p} ({n})" if len(h.profiles) > 1 else p for p, n in h.profiles.most_common())
        hashes = ", ".join(f"{d} ({_hash_note(d, h.profiles)}{f', {n} jobs' if len(h.config_hashes) > 1 else ''})"
                           for d, n in h.config_hashes.most_common())
        lines.append(f"  {study:<9} {stage:<18} {h.results:>5} committed  profile {profiles or '?'}  "
                     f"config {hashes or '?'}")
    return lines


def chosen_profile(held: dict) -> tuple[str | None, Counter]:
    """(the built-in profile most committed jobs name, or None; the job count of every profile named)."""
    named: Counter = Counter()
    for h in held.values():
        named.update(h.profiles)
    usable = [p for p, _ in named.most_common() if p in PROFILES]
    return (usable[0] if usable else None), named


def unrecorded_profile(layout, warn) -> tuple[str | None, str | None]:
    """For a root with no manifest: say on `warn` what it holds and return (the profile to plan with, the one
    study it holds); None for what cannot be told (no result; no built-in profile named; several studies)."""
    from store.holdings import holdings
    held = holdings(layout)
    if not held:
        return None, None
    profile, named = chosen_profile(held)
    studies = sorted({study for study, _ in held})
    study = studies[0] if len(studies) == 1 else None
    say(warn, "\n".join([f"note: {layout.display} has no manifest.json (a root written before roots recorded "
                          "their runs, or results copied in); its committed results say what it holds:",
                          *holding_lines(held)]), logging.INFO)
    others = ", ".join(f"{p} ({n} jobs)" for p, n in named.most_common() if p != profile)
    if profile is None:
        say(warn, f"note: no built-in profile computed them ({others}): pass --profile FILE.yaml (and the "
            "--set values of their run)", logging.INFO)
        return None, study
    say(warn, f"note: planning with --profile {profile}{f' --study {study}' if study else ''}, the profile of "
        f"{named[profile]} of its committed jobs" + (f" (the others: {others})" if others else "")
        + "; pass --profile (and --set, --study) to plan another", logging.INFO)
    return profile, study
