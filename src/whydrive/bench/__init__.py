"""Measured figures, each printed as JSON by `whydrive bench ...` and benchmarks/*.py."""
