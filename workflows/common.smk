# Shared helpers: config validation, paths, the CLI command. No rules here.
import sys
from pathlib import Path

from snakemake.utils import validate

validate(config, "config/config.schema.yaml")

DATADIR = config.get("datadir", "data")
CONFIGFILE = workflow.configfiles[-1]
PIPELINE = f"{sys.executable} -m pipeline --quiet"


wildcard_constraints:
    scene="(home|commercial)-[0-9]+",
    method="[a-z0-9-]+",


def world_dir(scene):
    return f"{DATADIR}/worlds/{scene}"


def run_dir(scene, method):
    return f"{DATADIR}/runs/{scene}/{method}"


def preset_of(wildcards):
    return config["methods"][wildcards.method]


def world_of(wildcards):
    return world_dir(wildcards.scene)


def run_of(wildcards):
    return run_dir(wildcards.scene, wildcards.method)


def all_targets():
    return [
        f"{run_dir(scene, method)}/evaluation.json"
        for scene in config["worlds"]
        for method in config["methods"]
    ]
