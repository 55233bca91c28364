# The paper benchmark. `make paper` -> reports/paper/ (mapping), `make paper-localization` ->
# reports/localization/paper/ (localization, on the same RAVEL maps), `make paper-all` -> both.
# Mapping: the ten benchmark worlds at full scale, every method of the paper's mapping tables, clean
# and +noise; RAVEL with the second global encoder (cnn-gem, clean only, for the Pearson-r-per-encoder
# table); the KITTI drive with pose ground truth. Localization: BPL, its ablations and the baselines
# on every world's continuous stream and five node paths (RAVEL map), clean and under the four query
# perturbations. The committed reports ran on generator sim-2 (docs/worlds.md);
# reports/paper-sim1 and reports/localization/paper-sim1 keep the complete sim-1 run.
#
# Time on this project's 2-core VM: `make paper` from nothing, in one piece, 1 h 06 min 44 s
# (2026-12-17, commit 3c68b1c, an Intel Xeon VM, VLAD-32: per world and condition ~98 s of ALIKED
# feature extraction). The committed reports/paper (current defaults, AMD EPYC VM) ran in two
# pieces; its second, on the idle VM, did 354 of the 402 jobs in 1 h 03 min 43 s with 119 s of
# feature extraction per set (reports/paper/run-timings.md): about 1 h 20 min from nothing. AMD VMs
# of other sessions were slower (a stopped one-piece attempt on 2026-12-16 took ~275 s a set and
# projected ~2 h 45 min; reports/paper/attempt-timings.md).
# `make paper-localization` (Intel VM, reports/localization/paper): the continuous streams'
# replays ~9.7 min a world (ten 200-frame encodings: five conditions x two scales), the node paths
# ~73 min for the ten worlds with `localize_jobs: stream`; 2 h 51 min in all once the maps exist.
# To narrow a run, set the subsets on the command line, e.g.
#   snakemake --configfile workflows/config/paper.yaml --config 'noise_worlds=[home-0,commercial-3]' ...
# or run `make paper-small` (20 min 23 s on the AMD VM). Sized for ALIKED at ~0.45 s per 320x240 image (AMD) and MNN +
# MAGSAC verification at ~60 ms per pair: 320x240 renders, ALIKED 1024 keypoints with faiss MNN
# (+ratio test 0.9) for every method, VLAD-64 global descriptors (the default since 2026-12-17;
# reports/localization/paper ran on 32-word maps, reports/paper is at 64). Feature extraction dominates (each
# mapped image and each replayed query frame is one extraction); the hloc-style top-20 baseline (every
# pair verified, ~2.3x RAVEL's verification) runs in `make paper-small` and benchmarks/bench_mapping.py.
# Both committed reports are full runs of this file, each in pieces that its summary lists
# (reports/paper two, reports/localization/paper three, on the maps of the previous mapping run).
# report_summary / localization_summary (unset here): the committed reports' hand-written summaries
# describe the committed run; name them only when regenerating the reports from that run.
datadir: data/paper
report_name: paper
# one Snakemake job per map instead of one per stage (same maps; docs/architecture.md)
map_jobs: run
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
  # tau from 2-means on the anchor pairs with >= 1 inlier (docs/mapping.md): a paper-scale tau
  ravel-nz: fast+nonzero-tau
  no-msf-nz: fast+no-msf+nonzero-tau
noise_methods: [ravel, ravel-factor, top2, top5, topk-ann, no-msf, no-msf-avp]
replay_maps: [clean/ravel]
# Two query protocols: the paper's (node paths: five random paths of 20 nodes per world, one query
# at each visited node, `pipeline paths`) and our harder continuous trajectories (stream00).
replay_streams: [stream, path, view]
paths:
  paths: 5
  nodes: 20
localize_conditions: [clean, rotation, rot+gauss, rot+poisson, rot+crop]
# one replay job per stream + query condition, every method in one process: 300 jobs instead of
# 2520 mostly 20-frame replays (docs/localization.md)
localize_jobs: stream
# bpl-pyr2 / vpr-pyr2: with the two-scale query pyramid (docs/localization.md, added after the
# committed sim-2 replays ran: reports/localization/paper has no pyramid rows; the development study
# is reports/localization/pyramid-dev). The extra scale costs ~half a full-size encoding per frame.
localize_methods: [bpl, bpl-k0, bpl-k1, bpl-k2, bpl-k4, bpl-fixed, bpl-lambda-adaptive, bpl-main, bpl-nojump, bpl-jump-lik, vpr, seq, placenav, bpl-pyr2, vpr-pyr2]
localize_perturbed_methods: [bpl, bpl-nojump, bpl-jump-lik, vpr, seq, placenav, bpl-pyr2, vpr-pyr2]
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
