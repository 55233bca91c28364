"""ULVN-style topological mapping pipeline: unordered photos -> verified visual graph.

Stages (one module each): ingest, features, descriptors, calibrate, retrieval, verify,
graph (MSF + strong-loop reinsertion), colmap_export, evaluate; replay: localize (BPL),
plan (BASS). See README.md and docs/ for the method and the artifact contracts.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
