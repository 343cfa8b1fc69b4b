"""Benchmarks: each prints a table; run with ``python -m tools.bench.<name>``."""
