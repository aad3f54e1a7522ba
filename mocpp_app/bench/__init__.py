"""Benchmarks (`mocpp bench ...`): print one figure a line, ratios against a baseline of the same run."""
