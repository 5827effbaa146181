"""Benchmarks: figures a user can rerun with ``python -m benchmarks.NAME``; never part of the tests."""
