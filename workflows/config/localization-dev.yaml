# The localization development set: the two paper-small worlds (home-1, commercial-1 at scale 0.6),
# their RAVEL maps, five node paths of 20 nodes each (the paper's protocol) and one continuous
# stream per world, every query condition on both. Localization choices (the jump share, the query
# pyramid) are made here, never on the ten benchmark worlds. This is the config behind
# reports/localization/pyramid-dev (run then from uncommitted copies with another datadir, which
# perturbed the node paths only: this file also perturbs the continuous streams, ~20 min more) and
# of the perfect-prior check in docs/localization.md (scripts/oracle_prior.py on its ravel maps):
#   .venv/bin/snakemake -s Snakefile --configfile workflows/config/localization-dev.yaml --cores 2 \
#       --keep-going -- localization_report
# The study's part took 1 h 05 min on the 2-core VM (worlds, maps, paths, 312 replays).
datadir: data/localization-dev
report_name: localization-dev
worlds: [home-1, commercial-1]
conditions: [clean]
methods:
  ravel: fast
replay_maps: [clean/ravel]
replay_streams: [path, stream]
paths:
  paths: 5
  nodes: 20
localize_conditions: [clean, rotation, rot+gauss, rot+poisson, rot+crop]
localize_methods: [bpl, vpr, bpl-pyr2, vpr-pyr2, bpl-pyr3, vpr-pyr3]
localize_perturbed_methods: [bpl, vpr, bpl-pyr2, vpr-pyr2, bpl-pyr3, vpr-pyr3]
sim:
  width: 320
  height: 240
  scale: 0.6
  streams: 1
  stream_frames: 200
build:
  export:
    enabled: false
