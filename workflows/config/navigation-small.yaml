# The reduced BASS navigation run that reports/navigation/ shows (what a 2-core VM shared with other
# jobs finished in about an hour on 2026-12-22): one paper world at full scale (home-1, the smallest
# home), its RAVEL `fast` map; 5 episodes per variant (the runs were stopped at the deadline, see
# reports/navigation/README.md for how many finished).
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
  episodes: 5
  variants:
    image: {}
    privileged: {controller: privileged}
  ablations:
    image-noise: {condition: noise}
    hops: {path_mode: hops}
    no-replan: {replan: false}
    image-hold: {off_path_hops: 1, replan_dwell: 3}
  ablation_worlds: [home-1]
# Shorter episodes and a 1 s control period (half the steps per metre of the 0.5 s default): one
# step cost ~23 s of wall time on the loaded VM (1.4 s of CPU: one ALIKED extraction).
navigate:
  dt_s: 1.0
  step_slack: 20
  max_start_goal_m: 5.0
