"""RAVEL mapping: the build stages, one module each, run in order by :mod:`pipeline.mapping.build`.

=========== ================================ ==============================================
stage       module                           writes (RUN/...)
=========== ================================ ==============================================
ingest      :mod:`.ingest`                   images.parquet
features    :mod:`.features`                 features/ (one entry per image content)
describe    :mod:`.descriptors`              descriptors.parquet (+ vocabulary)
calibrate   :mod:`.calibrate`                calibration.json, calibration_samples.parquet
retrieve    :mod:`.retrieve`                 candidates.parquet
verify      :mod:`.verify`                   verified.parquet (+ verify_chunks/)
prune       :mod:`.prune`                    edges.parquet, graph_stats.json
bridge      :mod:`.bridge`                   bridge.parquet (+ edges, graph_stats again); retrieval.bridge_k > 0
export      :mod:`.export`                   colmap/database.db (and ``reconstruct``: colmap/sparse/)
=========== ================================ ==============================================

:mod:`.matching` holds the local-feature matchers and RANSAC shared by calibrate and verify.
Mapping imports only the shared core (tests/test_layout.py).
"""
