"""Fourier insertion (backprojection), Wiener reconstruction and gold-standard half sets."""
