"""``<root>/manifest.json``: what every ``asyncwm run`` on a root was asked to do.

``{"runs": [entry, ...]}``, oldest first; an entry holds ``id``, ``profile`` (a name or a file
path), ``sets`` (the ``--set`` list), ``study``, ``config`` (the resolved profile as JSON),
``code_version``, ``host``, ``pid``, ``started_at``, and once the run ends ``ended_at`` and
``outcome`` (finished, failed, cancelled, crashed, stopped). An entry without ``outcome`` belongs
to a driver that is running or died; the next driver to hold a root whose lock covers the whole
root (:attr:`store.layout.Layout.lock_covers_root`) marks such entries ``interrupted`` (with
``noticed_at``, and no ``ended_at``: when it died is not known). Only the driver holding the root's
lock writes it; every write replaces the whole file atomically (through :mod:`store.fs`).
"""

from __future__ import annotations

import json
import os
import socket
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from store.layout import Layout

MANIFEST_NAME = "manifest.json"


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def manifest_path(root: Path) -> Path:
    return Path(root) / MANIFEST_NAME


class ManifestUnreadable(OSError):
    """The manifest exists but cannot be read (a filesystem error): a run must not write over it."""


def _read_raw(layout: Layout) -> tuple[bytes | None, str | None]:
    """(the manifest's bytes or None when there is none, why it cannot be read or None)."""
    try:
        return layout.fs.read_bytes(MANIFEST_NAME), None
    except FileNotFoundError:
        return None, None
    except OSError as exc:
        return None, f"cannot be read: {exc.strerror or exc}"


def _parse(raw: bytes) -> tuple[list[dict[str, Any]], str | None]:
    """(runs, None), or ([], why the bytes are not a manifest)."""
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return [], f"not UTF-8: {exc.reason} at byte {exc.start}"
    except ValueError as exc:
        return [], f"not JSON: {exc}"
    runs = data.get("runs") if isinstance(data, dict) else None
    if not isinstance(runs, list):
        return [], 'no "runs" list'
    return [r for r in runs if isinstance(r, dict)], None


def read_runs(layout: Layout) -> list[dict[str, Any]]:
    """The recorded runs, oldest first ([] when there is no manifest or it is unreadable: see `problem`)."""
    raw, _ = _read_raw(layout)
    return _parse(raw)[0] if raw else []


def recorded_tracking_uri(layout: Layout) -> str | None:
    """The tracking server the root's last run logged to, or None (it used the root's own database)."""
    runs = read_runs(layout)
    uri = runs[-1].get("tracking_uri") if runs else None
    return uri if isinstance(uri, str) and uri else None


def with_recorded_server(layout: Layout) -> Layout:
    """`layout` on the tracking server its last run logged to (`recorded_tracking_uri`), unless it names
    one already or the run used the root's own database."""
    if layout.tracking_uri_override or (server := recorded_tracking_uri(layout)) is None:
        return layout
    return layout.with_tracking(server)


def problem(layout: Layout) -> str | None:
    """Why the root's manifest cannot be read (None: it reads, or there is none). Commands warn with it; the
    next `run` keeps an undecodable file aside (`set_aside_unreadable`) rather than write over the history,
    and refuses to start while the file cannot be read at all."""
    raw, error = _read_raw(layout)
    return error if error is not None else (_parse(raw)[1] if raw else None)


def set_aside_unreadable(layout: Layout) -> str | None:
    """Holding the root: move a manifest whose bytes are not one to ``manifest.json.unreadable-<time>``
    (nothing is lost); returns that name, or None when it reads (or is absent). `ManifestUnreadable` when
    the file cannot be read at all: then nothing may write over it."""
    raw, error = _read_raw(layout)
    if error is not None:
        raise ManifestUnreadable(f"{layout.display}/{MANIFEST_NAME} {error}; not starting a run over it")
    if not raw or _parse(raw)[1] is None:
        return None
    name = f"{MANIFEST_NAME}.unreadable-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}"
    layout.fs.move_tree(MANIFEST_NAME, name)
    return name


def _write(layout: Layout, runs: list[dict[str, Any]]) -> None:
    text = json.dumps({"runs": runs}, indent=1, sort_keys=True, default=str) + "\n"
    layout.fs.write_bytes(MANIFEST_NAME, text.encode())


def start_run(layout: Layout, profile: str, sets: list[str], study: str, config: dict[str, Any],
              code_version: str, tracking_uri: str | None = None) -> str:
    """Append an entry for a run starting now (an unreadable manifest is kept aside first); returns its id.

    `tracking_uri`: the MLflow server the run logs to (`run --tracking-uri`, free of credentials), which
    the reading commands then use for this root (`recorded_tracking_uri`)."""
    set_aside_unreadable(layout)
    run_id = uuid.uuid4().hex[:12]
    entry = {"id": run_id, "profile": profile, "sets": list(sets), "study": study, "config": config,
             "code_version": code_version, "host": socket.gethostname(), "pid": os.getpid(), "started_at": _now(),
             **({"tracking_uri": tracking_uri} if tracking_uri else {})}
    _write(layout, [*read_runs(layout), entry])
    return run_id


def end_run(layout: Layout, run_id: str, outcome: str, counts: dict[str, int] | None = None) -> None:
    """Record how run ``run_id`` ended (``counts``: e.g. planned/done/failed/blocked)."""
    runs = read_runs(layout)
    for entry in runs:
        if entry.get("id") == run_id:
            entry.update(ended_at=_now(), outcome=outcome, **({"counts": counts} if counts else {}))
    _write(layout, runs)


def close_open_runs(layout: Layout) -> int:
    """Mark `interrupted` every entry that never recorded its end; call it holding the root (a local
    one): their drivers are gone (killed, or their machine died). Returns how many."""
    runs = read_runs(layout)
    open_ = [e for e in runs if "outcome" not in e]
    for entry in open_:
        entry.update(outcome="interrupted", noticed_at=_now())
    if open_:
        _write(layout, runs)
    return len(open_)


def latest_root(base: Path) -> Path | None:
    """The root under ``base`` (e.g. ``./asyncwm-runs``) whose manifest records the latest run start."""
    best: tuple[str, Path] | None = None
    try:
        children = sorted(p for p in Path(base).iterdir() if p.is_dir())
    except OSError:
        return None
    for child in children:
        try:
            runs = json.loads(manifest_path(child).read_text(encoding="utf-8")).get("runs") or []
        except (OSError, ValueError, AttributeError):
            continue
        started = max((str(r.get("started_at", "")) for r in runs if isinstance(r, dict)), default="")
        if started and (best is None or started >= best[0]):
            best = (started, child)
    return best[1] if best else None
