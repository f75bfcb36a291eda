"""Messages of every command: one logger hierarchy (``asyncwm.*``), one handler on stderr.

Results go to stdout with ``print``; everything said *about* the work (notes, warnings, errors, a run's
progress) goes through :func:`get` and prints on stderr as ``asyncwm: <message>`` (``asyncwm: warning:
…`` and ``asyncwm: error: …`` by level; ``asyncwm query: …`` for the loggers under ``asyncwm.cmd.``).
The handler is attached once, when this module is first imported, and writes to whatever
``sys.stderr`` is at that moment (so pytest's capture and a redirected stderr see it); the CLI's
``-q``/``-v`` set the level with :func:`setup`:

- ``-q`` (QUIET): warnings and errors only; a run prints only its closing summary.
- default (NORMAL): notes too; a run shows its live view on a terminal, periodic progress lines elsewhere.
- ``-v`` (VERBOSE): debug lines too; a run adds one line per finished job.
"""

from __future__ import annotations

import logging
import sys

ROOT = "asyncwm"
QUIET, NORMAL, VERBOSE = -1, 0, 1
_LEVELS = {QUIET: logging.WARNING, NORMAL: logging.INFO, VERBOSE: logging.DEBUG}
_TAGS = {logging.ERROR: "error", logging.CRITICAL: "error", logging.WARNING: "warning"}


class _Stderr(logging.StreamHandler):
    """A StreamHandler on the current ``sys.stderr`` (looked up at each message, not once)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:   # logging.StreamHandler.__init__ assigns it
        pass


class _Formatter(logging.Formatter):
    """``asyncwm: [tag: ]message``: the tag is the level's (error, warning) unless the call gives
    ``extra={"tag": …}`` (``None``: no tag, e.g. ``asyncwm: stopped: …`` is said at WARNING)."""

    def format(self, record: logging.LogRecord) -> str:
        name = record.name
        prefix = ROOT + (" " + name.rsplit(".", 1)[1] if name.startswith(ROOT + ".cmd.") else "")
        tag = record.__dict__.get("tag", _TAGS.get(record.levelno))
        return f"{prefix}: " + (f"{tag}: " if tag else "") + record.getMessage()


def _install() -> logging.Logger:
    root = logging.getLogger(ROOT)
    if not any(getattr(h, "asyncwm", False) for h in root.handlers):
        handler = _Stderr()
        handler.asyncwm = True
        handler.setFormatter(_Formatter())
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        root.propagate = False   # the root logger's handlers (a library's basicConfig) would say it twice
    return root


_install()


def get(name: str | None = None) -> logging.Logger:
    """``asyncwm`` (None) or ``asyncwm.<name>``; ``cmd.query`` prints as ``asyncwm query: …``."""
    return logging.getLogger(ROOT if not name else f"{ROOT}.{name}")


def setup(verbosity: int = NORMAL) -> None:
    """The level of every ``asyncwm.*`` message: QUIET, NORMAL or VERBOSE (the CLI's -q / -v)."""
    _install().setLevel(_LEVELS.get(max(QUIET, min(VERBOSE, verbosity)), logging.INFO))


def verbosity() -> int:
    """QUIET, NORMAL or VERBOSE, as :func:`setup` last set it."""
    level = logging.getLogger(ROOT).getEffectiveLevel()
    return QUIET if level > logging.INFO else VERBOSE if level <= logging.DEBUG else NORMAL


def say(out, message: str, level: int = logging.INFO, tag: str | None | bool = False, name: str | None = None) -> None:
    """`message` to a caller's own stream `out` (a test's buffer, a file) as ``asyncwm: …``, or through
    logging when `out` is None or stderr. `tag` False: the level's tag; a str or None: that tag / none."""
    extra = {} if tag is False else {"tag": tag}
    if out is None or out is sys.stderr or out is sys.__stderr__:
        get(name).log(level, message, extra=extra)
        return
    if level < logging.getLogger(ROOT).getEffectiveLevel():
        return
    shown = _TAGS.get(level) if tag is False else tag
    print("asyncwm: " + (f"{shown}: " if shown else "") + message, file=out, flush=True)
