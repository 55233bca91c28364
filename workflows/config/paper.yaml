# The paper benchmark (`make paper` -> reports/paper/ and reports/localization/paper/): what the
# committed reports hold (two exceptions at the end of this header). Mapping: the ten benchmark
# worlds at full scale, every method of the paper's mapping tables, clean and +noise; RAVEL with the
# second global encoder (cnn-gem, clean only, for the Pearson-r-per-encoder table); the KITTI drive
# with pose ground truth. Localization: BPL, its ablations and the baselines on every world's
# continuous stream and five node paths (RAVEL map), and the four query perturbations on every world.
# Worlds: reports/paper and reports/localization/paper ran on generator sim-1 (periodic textures);
# this commit draws sim-2 (non-periodic surface wear, docs/worlds.md), whose clean mapping is in
# reports/paper-sim2 (and its node-path replays in reports/localization/paper-sim2).
#
# Time on this project's 2-core VM (measured, see the reports' "How this was produced"): clean mapping
# of the ten worlds with the 7 methods and KITTI 1 h 05 min (sim-2 worlds, reports/paper-sim2; the
# sim-1 run took ~2.5 h while the VM was shared and the run restarted), +noise ~1 h more, cnn-gem
# ~20 min, the replays ~2.5 h: about 5 h in all, beyond the 2.5 h the issue asks for. To stay
# inside it, narrow the subsets on the command line, e.g.
#   snakemake --configfile workflows/config/paper.yaml --config 'noise_worlds=[home-0,commercial-3]' ...
# or run `make paper-small` (<= 20 min). Sized for ALIKED at ~0.45 s per 320x240 image and MNN +
# MAGSAC verification at ~60 ms per pair: 320x240 renders, ALIKED 1024 keypoints with faiss MNN
# (+ratio test 0.9) for every method, VLAD-32 global descriptors. Feature extraction dominates (each
# mapped image and each replayed query frame is one extraction); the hloc-style top-20 baseline (every
# pair verified, ~2.3x RAVEL's verification) runs in `make paper-small` and benchmarks/bench_mapping.py.
# Where the committed reports differ from a full run of this file: the localization report has the
# continuous streams' perturbations on four worlds only (home-0, home-1, commercial-0, commercial-1),
# the node paths' on all ten; the mapping report's KITTI rows have no cnn-gem run (posed collections
# are mapped with every method, this one included).
# report_summary / localization_summary (unset here): the committed reports' hand-written summaries
# describe the committed run; name them only when regenerating the reports from that run.
datadir: data/paper
report_name: paper
worlds: [home-0, home-1, home-2, home-3, home-4, commercial-0, commercial-1, commercial-2, commercial-3, commercial-4]
conditions: [clean, noise]
methods:
  ravel: fast
  ravel-factor: fast+loop-factor
  top2: fast+top2
  top5: fast+top5
  topk-ann: fast+topk-ann
  no-msf: fast+no-msf
  no-msf-avp: fast+no-msf-avp
  cnn-gem: fast+cnn-gem
noise_methods: [ravel, ravel-factor, top2, top5, topk-ann, no-msf, no-msf-avp]
replay_maps: [clean/ravel]
# Two query protocols: the paper's (node paths: five random paths of 20 nodes per world, one query
# at each visited node, `pipeline paths`) and our harder continuous trajectories (stream00).
replay_streams: [stream, path]
paths:
  paths: 5
  nodes: 20
localize_conditions: [clean, rotation, rot+gauss, rot+poisson, rot+crop]
localize_methods: [bpl, bpl-k0, bpl-k1, bpl-k2, bpl-k4, bpl-fixed, bpl-lambda-adaptive, bpl-main, bpl-nojump, vpr, seq, placenav]
localize_perturbed_methods: [bpl, bpl-nojump, vpr, seq, placenav]
# Real data with pose ground truth (KITTI drive, 51 frames): mapped by every method above and
# evaluated against overlaps derived from the poses (3 m / 60 degrees, docs/evaluation.md).
posed_collections:
  kitti-seq1:
    kind: kitti
    source: ../shared/data/kitti_seq1
sim:
  width: 320
  height: 240
  scale: 1.0
  streams: 1
  stream_frames: 200
build:
  export:
    enabled: false
