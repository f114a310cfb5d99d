"""Writing a benchmark's table to docs/results/, with the command that made it."""

from __future__ import annotations

import sys


def write_result(path: str, title: str, module: str, argv: list[str] | None, *parts: str) -> None:
    """A Markdown file: the title, the exact command (``python -m module args``), then the parts."""
    command = " ".join(sys.argv[1:] if argv is None else argv)
    body = "\n\n".join(parts)
    with open(path, "w") as out:
        out.write(f"# {title}\n\nCommand: `python -m {module} {command}`\n\n{body}\n")
