"""Harnesses that measure the runtime: `profile` (cost per workload and device) and `evaluate`."""
