"""Benchmarks: scenes and tasks registered by name, and the speed benchmark."""
