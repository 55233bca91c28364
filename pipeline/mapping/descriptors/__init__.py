"""RAVEL stage 2: global image descriptors (VLAD by default; CNN or user VPR checkpoints).

Public API: :func:`main` (the stage), :class:`QueryEncoder` (describe new frames like the map),
:func:`encode_collection`, and the pure helpers :func:`l2_normalise` and :func:`vlad`. Importing
this package does not import torch; the network encoders load it on first use.
"""

from __future__ import annotations

from .encode import QueryEncoder, descriptors_hash, encode_collection, main, vocabulary_key
from .vlad import Vocabulary, empty_descriptor, l2_normalise, vlad

__all__ = [
    "QueryEncoder",
    "Vocabulary",
    "descriptors_hash",
    "empty_descriptor",
    "encode_collection",
    "l2_normalise",
    "main",
    "vlad",
    "vocabulary_key",
]
