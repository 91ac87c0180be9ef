"""Plots: they draw results and compute nothing."""
