# The full paper benchmark (`make paper`): the ten benchmark worlds at full scale, clean and +noise,
# every method of the paper's mapping tables, then the BPL localization replay (BPL, its ablations
# and the baselines) on each world's RAVEL map under the five query conditions.
# Sized for 2 CPU cores in well under 2.5 hours: 320x240 renders, ALIKED 1024 keypoints with faiss
# MNN (+ratio test) for every method, VLAD-32 global descriptors. The hloc-style top-20 baseline
# (every pair verified; ~2.3x RAVEL's verification work) runs in `make paper-small` and in
# benchmarks/bench_mapping.py, not here; cnn-gem (a randomly initialised ResNet-18 + GeM, the only
# CNN that ships offline) is here for the per-encoder Pearson analysis.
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
replay_maps: [clean/ravel]
localize_conditions: [clean, rotation, rot+gauss, rot+poisson, rot+crop]
localize_methods: [bpl, bpl-k0, bpl-k1, bpl-k2, bpl-k4, bpl-fixed, bpl-lambda-adaptive, bpl-main, vpr, seq, placenav]
sim:
  width: 320
  height: 240
  scale: 1.0
  streams: 1
  stream_frames: 200
build:
  export:
    enabled: false
# Real data with pose ground truth (KITTI drive, 51 frames): mapped by every method above and
# evaluated against overlaps derived from the poses (3 m / 60 degrees, docs/evaluation.md).
posed_collections:
  kitti-seq1:
    kind: kitti
    source: ../shared/data/kitti_seq1
