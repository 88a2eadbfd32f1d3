"""The symbolic layer: global vehicle models, coordinate maps, and the relative derivation.

Nothing here is numeric; :mod:`egotrack.codegen` turns what this layer derives into code.
"""
