"""Benchmarks behind `make bench`: they print figures and ratios; nothing here is timed in the unit tests."""
