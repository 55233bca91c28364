# The demo / CI end-to-end config: a tiny world so a real Snakemake run takes a minute or two.
datadir: data/snakemake-demo
worlds: [home-0]
methods:
  ravel: fast
sim:
  width: 160
  height: 120
  scale: 0.35
  streams: 1
  stream_frames: 20
build:
  features:
    max_keypoints: 256
    resize_long_side: 160
  export:
    enabled: false
