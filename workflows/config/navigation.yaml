# The BASS navigation benchmark: `make paper-navigation` -> reports/navigation/. Closed-loop
# rollouts on the ten worlds' RAVEL maps (the same worlds, settings and maps as `make paper`:
# data/paper, built or reused), 20 episodes per world and variant; the main variants on every
# world, the ablations on every world too. Not run in full on the 2-core VM (an episode costs one
# ALIKED extraction per step, ~0.5-3 s there): reports/navigation/README.md states what ran
# (workflows/config/navigation-small.yaml) and the job count of this file (`snakemake -n`).
datadir: data/paper
map_jobs: run
worlds: [home-0, home-1, home-2, home-3, home-4, commercial-0, commercial-1, commercial-2, commercial-3, commercial-4]
conditions: [clean]
methods:
  ravel: fast
sim:
  width: 320
  height: 240
  scale: 1.0
  streams: 1
  stream_frames: 200
build:
  export:
    enabled: false
navigation:
  episodes: 20
  variants:
    image: {}
    image-noise: {condition: noise}
    privileged: {controller: privileged}
    privileged-noise: {controller: privileged, condition: noise}
  ablations:
    hops: {path_mode: hops}
    inverse: {path_mode: inverse}
    no-replan: {replan: false}
    delta1: {lookahead: 1}
    delta3: {lookahead: 3}
    vpr: {localizer: vpr}
    # not the paper's rule: hold the plan while the MAP vertex is within one hop of it, and replan
    # only after a deviation persisted 3 steps (reports/navigation/README.md: the diagnosis)
    image-hold: {off_path_hops: 1, replan_dwell: 3}
  ablation_worlds: [home-0, home-1, home-2, home-3, home-4, commercial-0, commercial-1, commercial-2, commercial-3, commercial-4]
