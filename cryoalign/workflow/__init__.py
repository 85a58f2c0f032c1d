"""Batch workflows: declared sweeps of simulate -> refine or sta -> evaluate cases."""
