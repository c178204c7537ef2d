"""Benchmarks (speed/accuracy suites) behind `photofield bench`."""
