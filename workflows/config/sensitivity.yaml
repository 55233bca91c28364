# Hyperparameter sensitivity (the paper's appendix): RAVEL with one field changed at a time, on the
# two worlds of `make paper-small` (same datadir and sim settings, so their worlds, features and
# verified pairs are reused). `make sensitivity` writes reports/sensitivity/.
#   anchors: the calibration seed picks anchor q0 (and with it qf);
#   tau_add factor of the appendix loop rule; k of the main-text k-means loop rule;
#   feature count (ALIKED 512 instead of 1024 keypoints; re-extracts and re-verifies).
datadir: data/paper-small
report_name: sensitivity
worlds: [home-1, commercial-1]
conditions: [clean]
methods:
  ravel: fast
  seed-1: {preset: fast, set: {calibration.seed: 1}}
  seed-2: {preset: fast, set: {calibration.seed: 2}}
  seed-3: {preset: fast, set: {calibration.seed: 3}}
  seed-4: {preset: fast, set: {calibration.seed: 4}}
  ravel-factor: fast+loop-factor
  factor-1-25: {preset: fast+loop-factor, set: {graph.tau_add_factor: 1.25}}
  factor-2: {preset: fast+loop-factor, set: {graph.tau_add_factor: 2.0}}
  factor-3: {preset: fast+loop-factor, set: {graph.tau_add_factor: 3.0}}
  factor-5: {preset: fast+loop-factor, set: {graph.tau_add_factor: 5.0}}
  k-3: {preset: fast, set: {graph.kmeans_k: 3}}
  k-5: {preset: fast, set: {graph.kmeans_k: 5}}
  k-20: {preset: fast, set: {graph.kmeans_k: 20}}
  kp-512: {preset: fast, set: {features.max_keypoints: 512}}
sim:
  width: 320
  height: 240
  scale: 0.6
  streams: 2
  stream_frames: 200
build:
  export:
    enabled: false
