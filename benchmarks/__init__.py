"""Benchmarks: measure and chart speed against accuracy (make bench)."""
