"""Bad-input errors for the I/O layer: :class:`cryoalign.errors.InputError`, re-exported."""

from cryoalign.errors import InputError

__all__ = ["InputError"]
