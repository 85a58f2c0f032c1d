"""The command line shared by the generators of docs/cli.md and docs/api.md."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable


def write_generated(render: Callable[[], str], default_output: Path,
                    argv: list[str] | None = None) -> int:
    """Write ``render()`` to ``argv[0]`` (default ``default_output``) and print the path."""
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else default_output
    out.write_text(render(), encoding="utf-8")
    print(out)
    return 0
