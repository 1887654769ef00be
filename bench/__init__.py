"""Benchmarks of slrigid (run ``python -m bench``); results go to BENCHMARKS.md."""
