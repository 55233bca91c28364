# Nightly builds of a plain photo folder (workflows/nightly.smk; docs/nightly.md):
#   snakemake nightly --configfile workflows/config/nightly.yaml --cores 2
# or, without this file: snakemake nightly --config images=DIR run=RUN_DIR --cores 2
images: data/photos
run: data/runs/nightly
nightly_preset: fast
nightly_gc: true
