# The reduced BASS navigation run that reports/navigation/ shows (what a 2-core VM shared with other
# jobs finishes in about an hour): one paper world at full scale (home-1, the smallest home), its
# RAVEL `fast` map, 100-frame stream; 8 episodes per variant; the ablations with 6 episodes.
# `make paper-navigation` runs workflows/config/navigation.yaml (ten worlds, 20 episodes).
datadir: data/nav
map_jobs: run
worlds: [home-1]
conditions: [clean]
methods:
  ravel: fast
sim:
  width: 320
  height: 240
  scale: 1.0
  streams: 1
  stream_frames: 100
build:
  export:
    enabled: false
navigation:
  episodes: 8
  variants:
    image: {}
    image-noise: {condition: noise}
    privileged: {controller: privileged}
  ablations:
    hops: {path_mode: hops}
    no-replan: {replan: false}
    vpr: {localizer: vpr}
  ablation_worlds: [home-1]
