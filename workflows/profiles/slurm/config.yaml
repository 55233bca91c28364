# Snakemake profile for a SLURM batch cluster (docs/architecture.md, "Running on more machines").
# Needs the executor plugin: pip install snakemake-executor-plugin-slurm (not in requirements.lock).
# Use: snakemake --profile workflows/profiles/slurm --configfile workflows/config/paper.yaml
executor: slurm
jobs: 100                  # jobs in the queue at once
latency-wait: 60           # s to wait for output files on the shared filesystem
retries: 1
default-resources:
  slurm_partition: "batch" # your partition
  runtime: 120             # minutes per job
  mem_mb: 8000
  cpus_per_task: 2
