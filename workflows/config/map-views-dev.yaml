# The map-view protocol (docs/worlds.md "Map views"; the paper's perturbation table) beside the
# node paths on the development set: the two paper-small worlds and their RAVEL maps, reused
# from `make paper-small` (same datadir, sim and build settings, so the maps are the same files),
# five node paths of 20 nodes per world and their map-view twins, every query condition:
#   .venv/bin/snakemake -s Snakefile --configfile workflows/config/map-views-dev.yaml --cores 2 \
#       --keep-going --rerun-triggers mtime --forcerun localization_report -- localization_report
# (--rerun-triggers mtime: the paper-small run built the maps with this config's settings under
# another job layout; without it Snakemake would rebuild them for the changed rule parameters;
# with it, Snakemake only sees a method added to the lists if the report is forced to rerun).
datadir: data/paper-small
report_name: map-views-dev
map_jobs: run
worlds: [home-1, commercial-1]
conditions: [clean]
methods:
  ravel: fast
replay_maps: [clean/ravel]
replay_streams: [path, view]
paths:
  paths: 5
  nodes: 20
localize_conditions: [clean, rotation, rot+gauss, rot+poisson, rot+crop]
localize_jobs: stream
localize_methods: [bpl, bpl-nojump, bpl-jump-lik, vpr, seq, placenav, bpl-pyr2, vpr-pyr2, bpl-jump-lik-pyr2, bpl-verify, vpr-verify]
localize_perturbed_methods: [bpl, bpl-nojump, bpl-jump-lik, vpr, seq, placenav, bpl-pyr2, vpr-pyr2, bpl-jump-lik-pyr2, bpl-verify, vpr-verify]
sim:
  width: 320
  height: 240
  scale: 0.6
  streams: 2
  stream_frames: 200
build:
  export:
    enabled: false
