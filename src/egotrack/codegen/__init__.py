"""Code generation: SymPy expressions into batched numeric functions, cached on disk."""

from .generate import BACKENDS, cached_functions, compile_source, default_backend, generate

__all__ = ["BACKENDS", "cached_functions", "compile_source", "default_backend", "generate"]
