"""Helpers that run RELION 3.1's binaries on files in a folder (used by interop tests and
benchmarks). Each raises with RELION's output if the command fails."""

from __future__ import annotations

import subprocess
from pathlib import Path


def run_relion(args: list[str], cwd: Path, timeout: float = 600) -> str:
    """Run a RELION command in ``cwd``; return its stdout."""
    result = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({result.returncode}):\n"
                           f"{result.stdout[-2000:]}\n{result.stderr[-2000:]}")
    return result.stdout
