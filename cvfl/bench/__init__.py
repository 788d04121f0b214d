"""Benchmarks of cvfl's algorithms and of the framework's overhead (plain functions returning dicts)."""
