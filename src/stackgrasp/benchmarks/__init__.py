"""Benchmarks: commands that time things and print figures with ratios to a baseline measured in the same run."""
