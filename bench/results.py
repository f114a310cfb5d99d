"""Writing a benchmark's table to docs/results/, with the command that made it."""

from __future__ import annotations

import sys


def write_result(path: str, title: str, module: str, argv: list[str] | None, *parts: str) -> None:
    """A Markdown file: the title, the exact command (``python -m module args``), then the parts."""
    command = " ".join(sys.argv[1:] if argv is None else argv)
    body = "\n\n".join(parts)
    with open(path, "w") as out:
        out.write(f"# {title}\n\nCommand: `python -m {module} {command}`\n\n{body}\n")


def print_above(bar, *values, **kwargs) -> None:
    """``print(*values, **kwargs)`` while the tqdm ``bar`` is on the terminal: the bar is cleared, the text
    printed as ``print`` would print it (to stdout or ``file``, ``flush`` and all), and the bar drawn again
    below it. With the bar disabled (stderr not a terminal) this is ``print`` itself."""
    with bar.external_write_mode(file=kwargs.get("file")):
        print(*values, **kwargs)
