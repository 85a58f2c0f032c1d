"""Image formation: contrast transfer function, missing wedge, noise."""

from cryoalign.optics.ctf import ctf_2d, ctf_values, electron_wavelength_angstrom
from cryoalign.optics.noise import add_noise_at_snr, noise_sigma_for_snr
from cryoalign.optics.wedge import ctf_3d, wedge_mask

__all__ = ["ctf_2d", "ctf_values", "electron_wavelength_angstrom", "add_noise_at_snr",
           "noise_sigma_for_snr", "ctf_3d", "wedge_mask"]
