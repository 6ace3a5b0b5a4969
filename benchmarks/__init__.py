"""Benchmarks: single-file scripts that print figures (run as python -m benchmarks.<name>)."""
