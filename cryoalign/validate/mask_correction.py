"""The masked FSC corrected for the mask by phase randomisation (Chen et al., Ultramicroscopy
2013; RELION's ``relion_postprocess``).

A mask multiplies both half maps by the same function, which correlates their noise: the
masked FSC stays high where there is no signal, the more so the tighter and harder the
mask. Randomising both halves' phases beyond the shell where the unmasked FSC falls below
0.8 removes their signal there; what the same mask then makes of them, ``FSC_n``, is the
mask's own correlation, and ``FSC_true = (FSC_t - FSC_n) / (1 - FSC_n)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cryoalign.fourier.frequencies import radial_frequency
from cryoalign.fourier.transforms import irfft_centered, rfft_centered
from cryoalign.types import FSCCurve
from cryoalign.validate.fsc import fsc

#: RELION's ``--randomize_at_fsc``: phases are randomised from the first shell where the
#: unmasked FSC falls below it; the correction starts ``CORRECTION_OFFSET_SHELLS`` beyond
RANDOMISE_AT_FSC = 0.8
CORRECTION_OFFSET_SHELLS = 2
#: Phase-randomised FSCs averaged (RELION draws one): one draw's FSC_n varies by a few
#: hundredths per shell, enough to move a fitted B-factor by tens of Å^2 between seeds
RANDOM_DRAWS = 8


@dataclass(frozen=True)
class MaskedFSC:
    """The FSCs of a post-processing run, one frequency axis; ``randomised_from_shell``:
    the first shell whose phases were randomised (``None``: the unmasked FSC never fell
    below the threshold, nothing was randomised and ``corrected`` is ``masked``)."""

    unmasked: FSCCurve
    masked: FSCCurve
    phase_randomised: FSCCurve
    corrected: FSCCurve
    randomised_from_shell: int | None

    def curves(self) -> dict[str, FSCCurve]:
        """The four curves by label, for tables and plots."""
        return {"corrected": self.corrected, "unmasked": self.unmasked, "masked": self.masked,
                "phase randomised masked": self.phase_randomised}


def randomise_phases_beyond(volume: np.ndarray, shell: float, rng: np.random.Generator) -> np.ndarray:
    """``volume`` ``(D, D, D)`` with the phase of every Fourier coefficient at radius
    ``>= shell`` (Fourier pixels, unrounded, corners beyond Nyquist included) replaced by one
    uniform in [0, 2 pi); amplitudes kept. The phases are those of the spectrum of real white
    noise, so the Hermitian pairs of the rfft's ``kx = 0`` plane stay pairs."""
    volume = np.asarray(volume, dtype=np.float64)
    spectrum = rfft_centered(volume, 3)
    beyond = radial_frequency(volume.shape) * volume.shape[0] >= shell
    noise = rfft_centered(rng.standard_normal(volume.shape), 3)
    spectrum[beyond] = np.abs(spectrum[beyond]) * np.exp(1j * np.angle(noise[beyond]))
    return irfft_centered(spectrum, volume.shape)


def randomisation_shell(unmasked: np.ndarray, threshold: float = RANDOMISE_AT_FSC) -> int | None:
    """The first shell ``i > 0`` where the unmasked FSC is below ``threshold`` (``None``: none)."""
    below = np.nonzero(np.asarray(unmasked)[1:] < threshold)[0]
    return int(below[0]) + 1 if below.size else None


def corrected_values(masked: np.ndarray, randomised: np.ndarray, from_shell: int) -> np.ndarray:
    """``FSC_true`` per shell: the masked FSC below ``from_shell + 2`` (RELION's offset, past
    the artefacts at the randomisation edge), ``(t - n) / (1 - n)`` from there, negative
    where the randomised FSC exceeds the masked one (as ``relion_postprocess`` 3.0-4.0;
    RELION's refinement sets those shells to 0)."""
    t, n = np.asarray(masked, dtype=np.float64), np.asarray(randomised, dtype=np.float64)
    corrected = (t - n) / np.where(n < 1.0, 1.0 - n, 1.0)
    keep = np.arange(len(t)) < from_shell + CORRECTION_OFFSET_SHELLS
    return np.where(keep, t, corrected)


def mask_corrected_fsc(half1: np.ndarray, half2: np.ndarray, mask: np.ndarray,
                       pixel_size_angstrom: float, rng: np.random.Generator,
                       randomise_at_fsc: float = RANDOMISE_AT_FSC, draws: int = RANDOM_DRAWS) -> MaskedFSC:
    """Unmasked, masked, phase-randomised masked and corrected FSC of two ``(D, D, D)``
    half maps under ``mask`` (values in [0, 1]); the phase-randomised FSC is the mean of
    ``draws`` draws of each half's phases from ``rng``."""
    unmasked = fsc(half1, half2, pixel_size_angstrom)
    masked = fsc(half1, half2, pixel_size_angstrom, mask)
    shell = randomisation_shell(unmasked.values, randomise_at_fsc)
    if shell is None:
        return MaskedFSC(unmasked, masked, masked, masked, None)
    mean = np.mean([fsc(randomise_phases_beyond(half1, shell, rng),
                        randomise_phases_beyond(half2, shell, rng), pixel_size_angstrom, mask).values
                    for _ in range(draws)], axis=0)
    randomised = FSCCurve(mean, masked.frequency_per_angstrom, pixel_size_angstrom)
    corrected = FSCCurve(corrected_values(masked.values, randomised.values, shell),
                         masked.frequency_per_angstrom, pixel_size_angstrom)
    return MaskedFSC(unmasked, masked, randomised, corrected, shell)


def last_shell_above(values: np.ndarray, threshold: float = 0.143) -> int:
    """The last shell before the FSC first falls below ``threshold`` (0: below from shell 1
    on), as ``relion_postprocess`` walks it."""
    below = np.nonzero(np.asarray(values)[1:] < threshold)[0]
    return int(below[0]) if below.size else len(values) - 1


def relion_fsc_choice(fscs: MaskedFSC, force_mask: bool = False) -> str:
    """Which FSC ``relion_postprocess`` (3.1, ``postprocessing.cpp``) takes its
    ``rlnFinalResolution`` from and sharpens with: the corrected masked one (``fsc_true``),
    unless the unmasked FSC stays above 0.143 to a later shell, when it warns that the mask
    cuts density and uses the unmasked one (``"unmasked"``), or with ``force_mask`` keeps
    the corrected one."""
    ahead = last_shell_above(fscs.unmasked.values) > last_shell_above(fscs.corrected.values)
    return "unmasked" if ahead and not force_mask else "corrected"


def relion_final_resolution(curve: FSCCurve, box_size: int) -> float:
    """``relion_postprocess`` 3.1's ``rlnFinalResolution`` from the FSC it uses: the box
    (Å) over the last shell at or above 0.143, not interpolated (999 if none)."""
    i = last_shell_above(curve.values)
    return box_size * curve.pixel_size_angstrom / i if i > 0 else 999.0
