"""Sweeps: a base config over axes of dotted keys, run on Dask, into a table."""
