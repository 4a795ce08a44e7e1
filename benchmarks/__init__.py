"""Benchmarks, run from a checkout: ``python -m benchmarks.swarm``, ``python -m benchmarks.step``, ... (not installed)."""
