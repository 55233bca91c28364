"""ULVN-style topological mapping pipeline: unordered photos -> verified visual graph -> BPL + BASS.

The package is laid out the way the pipeline is (docs/architecture.md, "Layout"):

- ``pipeline.mapping``: RAVEL, one module per build stage (ingest, features, descriptors for the
  ``describe`` stage, calibrate, retrieve, verify, prune, export) and ``build``, which runs them;
- ``pipeline.replay``: the separate replay stage: BPL (``transition``, ``likelihood``, ``bpl``),
  the replay driver and the ``localize`` command, baselines, the verified likelihood, BASS
  (``plan``) and the adapters of real recordings (``sources``);
- ``pipeline.sim``: the simulated worlds, their renders and ground truth, image perturbations;
- ``pipeline.evaluate``: scoring a map against ground truth; ``pipeline.report``: tables, figures,
  ``inspect`` and ``timings``;
- the shared core at the top: ``config``, ``config_schema``, ``artifacts``, ``errors``, ``log``,
  ``locks``; the entry points ``cli`` (``python -m pipeline``) and ``demo``.

Which part may import which is enforced by tests/test_layout.py.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
