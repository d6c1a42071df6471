"""Benchmarks: `python -m benchmarks.bench_<name>` prints costs as ratios (DESIGN.md 8)."""
