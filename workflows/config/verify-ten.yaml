# The verified likelihood on the ten benchmark worlds (`make paper-verify` ->
# reports/localization/verify-ten-w100/): BPL and single-frame VPR with and without the verified
# likelihood (each frame's 10 nearest map vertices re-scored by local-feature matching at three
# scales, docs/localization.md; `bpl-verify-k1` with K = 1, reports/localization/verify-k.md), the jump
# share spread by the likelihood, and the baselines `seq`
# and `placenav`, on the five node paths of 20 nodes per world (the paper's protocol) under every
# query condition. The RAVEL maps are those of `make paper` (same datadir, same `fast` preset): a
# mapping run already on disk is reused, a missing one is built (~3.5 min a world on the 2-core VM).
# The committed report also holds the clean continuous streams, replayed by a separate call that its
# summary names (this file replays the node paths only, where the issue's targets are set).
# Time on the 2-core VM once the maps exist: about 2 h (5000 frames of verification at ~0.7-1.2 s,
# plus the query encoding; the committed run took 7127 + 371 s for these node paths, in two steps,
# see its summary). The counts and query descriptors are cached in each run, so a rerun after a
# stop does only what is missing.
datadir: data/paper
report_name: verify-ten-w100
worlds: [home-0, home-1, home-2, home-3, home-4, commercial-0, commercial-1, commercial-2, commercial-3, commercial-4]
conditions: [clean]
# one Snakemake job per map instead of one per stage (same maps as paper.yaml)
map_jobs: run
methods:
  ravel: fast
replay_maps: [clean/ravel]
replay_streams: [path]
paths:
  paths: 5
  nodes: 20
localize_conditions: [clean, rotation, rot+gauss, rot+poisson, rot+crop]
# one job per node path + query condition, every method in one process (the verified methods share
# one computation of the counts per path and condition)
localize_jobs: stream
localize_methods: [bpl, bpl-jump-lik, vpr, seq, placenav, bpl-verify, vpr-verify, bpl-verify-k1]
localize_perturbed_methods: [bpl, vpr, seq, placenav, bpl-verify, vpr-verify, bpl-verify-k1]
sim:
  width: 320
  height: 240
  scale: 1.0
  streams: 1
  stream_frames: 200
build:
  export:
    enabled: false
