"""Matplotlib figures (returned, never shown). Import submodules directly."""
