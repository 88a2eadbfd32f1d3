"""Code generation: SymPy expressions -> one IR of scalar statements -> NumPy or numba code, cached on disk."""

from .generate import BACKENDS, cached_functions, cached_kernels, default_backend, kernel

__all__ = ["BACKENDS", "cached_functions", "cached_kernels", "default_backend", "kernel"]
