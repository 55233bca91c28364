# Default workflow config: one small world, RAVEL with the fast preset.
# Sections build/sim/localize/navigate/evaluate hold fields of the dataclasses in pipeline/config.py
# (see workflows/config/config.schema.yaml, generated from them, for every field and its unit).
datadir: data
worlds: [home-0]
methods:
  ravel: fast
sim:
  width: 320
  height: 240
  scale: 0.6
  streams: 1
  stream_frames: 120
build: {}
