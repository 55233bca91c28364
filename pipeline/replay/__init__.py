"""Replay of image streams against a map: baselines, metrics and real-stream adapters.

- :mod:`pipeline.replay.baselines`: single-frame VPR, graph sequence matching, a PlaceNav-style
  filter and the BPL ablations, selectable by name (``METHODS``);
- :mod:`pipeline.replay.metrics`: accuracy, within-1-hop accuracy, kidnap recovery;
- :mod:`pipeline.replay.sources`: adapters that turn real data (KITTI, the corridor set, a folder
  with a CSV of positions) into dataset directories the standard ``build`` + ``localize`` run on.

The filter itself and the replay ``main`` live in :mod:`pipeline.localize`.
"""

__all__ = ["baselines", "metrics", "sources"]
