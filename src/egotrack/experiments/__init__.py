"""Experiments built on the library: the paper's study, sweeps, evaluation on recordings and the
observability study, with their configuration, shared setup, executors and reports.

Nothing in the library below imports this package (``tests/test_architecture.py`` checks it).
"""
