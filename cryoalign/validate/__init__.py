"""Validation metrics: Fourier shell correlation and resolution."""
