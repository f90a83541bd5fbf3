"""Benchmarks: the paper's tables on the simulated cell, and speed (``fitngp bench ...``)."""
