# Wiring only: the rules live in workflows/*.smk and call the pipeline CLI.
from snakemake.utils import min_version

min_version("9.0")


configfile: "workflows/config/default.yaml"


include: "workflows/common.smk"
include: "workflows/sim.smk"
include: "workflows/map.smk"
include: "workflows/evaluate.smk"
include: "workflows/real.smk"
include: "workflows/replay.smk"
include: "workflows/navigation.smk"
include: "workflows/paper.smk"
include: "workflows/nightly.smk"


rule all:
    default_target: True
    input:
        all_targets(),


rule navigate_all:
    input:
        navigation_targets(),


rule replay_all:
    input:
        replay_targets(),
