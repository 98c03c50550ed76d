"""Operator tools: the benchmark, schedule sweeps, the security kit and the live fleet status."""
