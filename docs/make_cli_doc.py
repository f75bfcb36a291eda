"""Write docs/CLI.md from the CLI's own ``--help`` (the top level and every command), or check that it is current.

    python docs/make_cli_doc.py           # (re)write docs/CLI.md
    python docs/make_cli_doc.py --check   # exit 1 when docs/CLI.md differs from what the CLI prints now

The help is rendered at a fixed width (``COLUMNS=100``), so the page does not depend on the terminal.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "CLI.md"
WIDTH = "100"


def help_text(*args: str) -> str:
    """What ``asyncwm ARGS --help`` prints (in this process: the same parser the console script builds)."""
    from orchestrator import cli

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        cli.main([*args, "--help"])
    return out.getvalue().rstrip() + "\n"


def commands(top: str) -> list[str]:
    """The subcommands named in the top-level usage's ``{a,b,...}``."""
    found = re.search(r"\{([a-z_,-]+)\}", top)
    if not found:
        raise SystemExit("make_cli_doc: no {command,...} list in `asyncwm --help`")
    return found.group(1).split(",")


def page() -> str:
    os.environ["COLUMNS"] = WIDTH
    top = help_text()
    names = commands(top)
    parts = ["# Command-line reference", "",
             "Generated from `asyncwm --help` and each command's `--help` by `python docs/make_cli_doc.py` "
             "(`tests/test_docs.py` fails when this page is not current). The README's commands table is the "
             "short version.", "",
             "Commands: " + ", ".join(f"[`{n}`](#asyncwm-{n})" for n in names) + ".", "",
             "## asyncwm", "", "```text", top.rstrip(), "```", ""]
    for name in names:
        parts += [f"## asyncwm {name}", "", "```text", help_text(name).rstrip(), "```", ""]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    sys.path.insert(0, str(REPO))
    text = page()
    if "--check" in argv:
        if not PAGE.is_file() or PAGE.read_text(encoding="utf-8") != text:
            print("docs/CLI.md is not current: run `python docs/make_cli_doc.py`", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text, encoding="utf-8")
    print(f"wrote {PAGE} ({len(text.splitlines())} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
