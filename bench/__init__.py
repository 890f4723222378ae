"""Benchmarks (not tests): run them as scripts, they print figures and assert nothing."""
