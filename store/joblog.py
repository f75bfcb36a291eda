"""A job's log: ``artifacts/<stage>/<key>/job.log``, every attempt appended under a header.

:func:`capture` redirects this process's file descriptors 1 and 2 into the log, and points
``sys.stdout``/``sys.stderr`` at them (so output of C code, of subprocesses and of ``warnings``
lands there too, not only ``print``), and restores both afterwards: Ray reuses worker processes for other jobs. :func:`read_log` and
:func:`attempts` are the reader side (``asyncwm logs``).
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

LOG_NAME = "job.log"
ATTEMPT_HEADER = "=== asyncwm attempt "


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()


@contextlib.contextmanager
def capture(path: Path, title: str = "") -> Iterator[Path]:
    """Send fds 1 and 2 (and so ``sys.stdout``/``sys.stderr``) to ``path`` (appended) until exit."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _flush()
    log_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    header = (f"{ATTEMPT_HEADER}{datetime.now(UTC).isoformat(timespec='seconds')} on {socket.gethostname()} "
              f"pid {os.getpid()}{(' ' + title) if title else ''} ===\n")
    os.write(log_fd, header.encode())
    saved = (os.dup(1), os.dup(2))
    streams = (sys.stdout, sys.stderr)
    try:
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        # whatever sys.stdout/err were (a host may have replaced them), Python's output follows the fds
        sys.stdout = open(1, "w", buffering=1, encoding="utf-8", errors="replace", closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, encoding="utf-8", errors="replace", closefd=False)  # noqa: SIM115
        yield path
    finally:
        _flush()
        sys.stdout, sys.stderr = streams
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, log_fd):
            os.close(fd)


def read_log(path: Path, tail: int | None = None) -> str | None:
    """The log's text (its last ``tail`` lines), or None when there is none."""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    if tail is not None:
        lines = text.splitlines(keepends=True)
        text = "".join(lines[-tail:]) if tail > 0 else ""
    return text


def attempts(path: Path) -> int:
    """How many attempts wrote to the log."""
    text = read_log(path)
    return 0 if text is None else sum(1 for line in text.splitlines() if line.startswith(ATTEMPT_HEADER))
