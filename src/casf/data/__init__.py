"""Demonstration data: episodes to training windows, and the data sets the benchmarks use."""

from casf.data.windows import make_windows

__all__ = ["make_windows"]
