"""JSON records of running and failed jobs under ``<root>/ledger/``.

``ledger/running/<key>.json`` says a worker has started a job (pid, host, started_at, stage,
study, cell name); ``ledger/failed/<key>.json`` says its last attempt failed, with the reason
and traceback. Both are advisory: the committed result file is the only truth of "done"
(a SIGKILLed worker never clears its running record, so :func:`running` reports whether the
pid is still alive when it ran on this host). Every file is written atomically through the root's
filesystem (:mod:`store.fs`), and every
string in a record is scrubbed of credentials first (:func:`store.redact.redact`).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from store.atomic import pid_alive
from store.layout import Layout
from store.redact import redact_record
from store.results import check_name

MAX_TRACEBACK_CHARS = 20_000


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _running_dir(layout: Layout) -> Path:
    return layout.ledger_dir / "running"


def _failed_dir(layout: Layout) -> Path:
    return layout.ledger_dir / "failed"


def _write(layout: Layout, path: Path, record: dict[str, Any]) -> Path:
    text = json.dumps(redact_record(record), indent=2, sort_keys=True, default=str) + "\n"
    layout.fs.write_bytes(layout.rel(path), text.encode())
    return path


def _read_text(layout: Layout, path: Path) -> str:
    """FileNotFoundError when absent."""
    return layout.fs.read_bytes(layout.rel(path)).decode("utf-8")


def _unlink(layout: Layout, path: Path) -> None:
    layout.fs.delete_file(layout.rel(path), missing_ok=True)


def _read_all(layout: Layout, directory: Path) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []
    for name in layout.fs.list_files(layout.rel(directory)):
        if name.startswith(".") or not name.endswith(".json"):
            continue
        try:
            record = json.loads(_read_text(layout, directory / name))
        except (FileNotFoundError, json.JSONDecodeError):
            continue  # cleared meanwhile (or not ours)
        if isinstance(record, dict):
            records.append(record)
    return records


def mark_running(layout: Layout, key: str, info: dict[str, Any] | None = None) -> Path:
    """Record that this process started job ``key``.

    ``info`` typically holds ``stage``, ``study`` and ``cell`` (readable name); ``pid``,
    ``host`` and ``started_at`` default to this process, this host and now.
    """
    check_name("key", key)
    record = {"pid": os.getpid(), "host": socket.gethostname(), "started_at": _now()}
    record.update(info or {})
    record["key"] = key
    return _write(layout, _running_dir(layout) / f"{key}.json", record)


def clear_running(layout: Layout, key: str) -> None:
    """Remove the running record of ``key`` (no error when there is none)."""
    check_name("key", key)
    _unlink(layout, _running_dir(layout) / f"{key}.json")


def running(layout: Layout) -> list[dict[str, Any]]:
    """Running records, each with ``alive``: True/False when it ran on this host, else None."""
    here = socket.gethostname()
    records = _read_all(layout, _running_dir(layout))
    for record in records:
        pid = record.get("pid")
        if record.get("host") == here and isinstance(pid, int):
            record["alive"] = pid_alive(pid)
        else:
            record["alive"] = None
    return records


def record_failure(layout: Layout, key: str, info: dict[str, Any] | None, reason: str, traceback: str = "") -> Path:
    """Record that job ``key`` failed (and clear its running record).

    Keeps ``attempts`` (how many failures were recorded for this key) and the first failure
    time; ``traceback`` is truncated to its last :data:`MAX_TRACEBACK_CHARS` characters.
    """
    check_name("key", key)
    path = _failed_dir(layout) / f"{key}.json"
    previous: dict[str, Any] = {}
    with contextlib.suppress(FileNotFoundError, json.JSONDecodeError):
        previous = json.loads(_read_text(layout, path))
    if len(traceback) > MAX_TRACEBACK_CHARS:
        traceback = "...\n" + traceback[-MAX_TRACEBACK_CHARS:]
    record: dict[str, Any] = {"pid": os.getpid(), "host": socket.gethostname()}
    record.update(info or {})
    now = _now()
    record.update(
        key=key,
        reason=reason,
        traceback=traceback,
        failed_at=now,
        first_failed_at=previous.get("first_failed_at", previous.get("failed_at", now)),
        attempts=int(previous.get("attempts", 0)) + 1,
    )
    out = _write(layout, path, record)
    clear_running(layout, key)
    return out


def failures(layout: Layout) -> list[dict[str, Any]]:
    """Failure records (one per key, the latest attempt), oldest first."""
    return sorted(_read_all(layout, _failed_dir(layout)), key=lambda r: str(r.get("failed_at", "")))


def failure(layout: Layout, key: str) -> dict[str, Any] | None:
    """The failure record of one key, or None."""
    check_name("key", key)
    try:
        return json.loads(_read_text(layout, _failed_dir(layout) / f"{key}.json"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def clear_failure(layout: Layout, key: str) -> None:
    """Forget the failure of ``key`` (e.g. when it is retried and commits)."""
    check_name("key", key)
    _unlink(layout, _failed_dir(layout) / f"{key}.json")
