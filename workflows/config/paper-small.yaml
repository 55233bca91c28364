# Reduced paper benchmark (`make paper-small`): 2 worlds (one home, one commercial) at 0.6 scale, 320x240, every method, clean and +noise.
# Choices for 2 CPU cores: ALIKED 1024 keypoints at the render size with faiss MNN (+ratio test) for
# every method (LightGlue costs ~0.4-1 s per pair here), VLAD-64 descriptors
# (the default since 2026-12-17; the committed paper-small report ran with 32 words).
datadir: data/paper-small
report_name: paper-small
# the hand-written notes on the committed run: the regenerated report keeps them under its generated
# 'How this was produced' (update them when the numbers change)
report_summary: reports/paper-small/summary.md
# one Snakemake job per map instead of one per stage (same maps; 0.86x the wall time on home-1,
# reports/bench/workflow.md)
map_jobs: run
worlds: [home-1, commercial-1]
conditions: [clean, noise]
methods:
  ravel: fast
  ravel-factor: fast+loop-factor
  top2: fast+top2
  top5: fast+top5
  topk-ann: fast+topk-ann
  no-msf: fast+no-msf
  no-msf-avp: fast+no-msf-avp
  hloc: fast+hloc
sim:
  width: 320
  height: 240
  scale: 0.6
  streams: 2
  stream_frames: 200
build:
  export:
    enabled: false
