"""Pose search: CTF-weighted, noise-whitened Fourier cross-correlation as batched GEMMs."""
