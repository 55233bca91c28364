"""The replay stage: BPL localization and BASS planning on a built map.

- :mod:`pipeline.replay.transition`, :mod:`pipeline.replay.likelihood`, :mod:`pipeline.replay.bpl`:
  the filter (multi-hop transition, likelihood with adaptive lambda, entropy-adaptive fusion);
- :mod:`pipeline.replay.mapdata` (the map as the replay reads it), :mod:`pipeline.replay.queries`
  (query frames, perturbation, the query-descriptor cache), :mod:`pipeline.replay.driver` (the
  replay loop) and :mod:`pipeline.replay.localize` (the ``localize`` command);
- :mod:`pipeline.replay.verified`: the optional verified likelihood;
- :mod:`pipeline.replay.plan`: BASS (widest path, subgoals, deviation and replanning);
- :mod:`pipeline.replay.baselines`: single-frame VPR, graph sequence matching, a PlaceNav-style
  filter and the BPL ablations, selectable by name (``METHODS``);
- :mod:`pipeline.replay.metrics`: accuracy, within-1-hop accuracy, kidnap recovery;
- :mod:`pipeline.replay.sources`: adapters that turn real data (KITTI, the corridor set, a folder
  with a CSV of positions) into dataset directories the standard ``build`` + ``localize`` run on.
"""

__all__ = ["baselines", "metrics", "sources"]
