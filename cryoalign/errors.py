"""Bad user input: the one exception the command line reports as its user's fault (exit 2).

At the bottom of the package, so that every layer can raise it; ``cryoalign.io.errors``
re-exports it.
"""

from __future__ import annotations

import os


class InputError(ValueError):
    """Bad input data. The message names the file, the field and what was expected.

    Example: ``particles.star: column rlnDefocusU: expected a number, got 'abc' (row 3)``.
    """

    @classmethod
    def at(cls, path: str | os.PathLike, field: str, expected: str, got: object = None,
           where: str | None = None) -> "InputError":
        """Build ``"{path}: {field}: expected {expected}[, got {got!r}][ ({where})]"``."""
        msg = f"{os.fspath(path)}: {field}: expected {expected}"
        if got is not None:
            msg += f", got {got!r}"
        if where:
            msg += f" ({where})"
        return cls(msg)
