# Shared helpers: config validation, paths, the CLI command. No rules here.
import functools
import json
import shlex
import sys
from pathlib import Path

from snakemake.utils import validate

validate(config, "config/config.schema.yaml")

DATADIR = config.get("datadir", "data")
# The config the run was started with: the last --configfile on the command line (Snakemake lists
# those before the Snakefile's own `configfile:` default), else that default.
CONFIGFILE = (list(workflow.overwrite_configfiles) or list(workflow.configfiles))[-1]
PIPELINE = f"{sys.executable} -m pipeline --quiet"
CONDA_ENV = "envs/pipeline.yaml"


wildcard_constraints:
    scene="(home|commercial)-[0-9]+",
    condition="clean|noise",
    method="[a-z0-9-]+",


def world_dir(scene, condition="clean"):
    """The dataset a map is built from: the world itself, or its +noise copy."""
    if condition == "noise":
        return f"{DATADIR}/worlds-noise/{scene}"
    return f"{DATADIR}/worlds/{scene}"


def run_dir(scene, condition, method):
    return f"{DATADIR}/runs/{scene}/{condition}/{method}"


def method_spec(method):
    """A method of config["methods"] as {"preset": P, "set": {section.field: value}}."""
    spec = config["methods"][method]
    return spec if isinstance(spec, dict) else {"preset": spec}


def preset_of(wildcards):
    return method_spec(wildcards.method)["preset"]


def overrides_of(wildcards):
    """`--set build.SECTION.FIELD=VALUE` flags of a method's variant (JSON values, parsed as YAML)."""
    sets = method_spec(wildcards.method).get("set", {})
    return " ".join(f"--set build.{k}={json.dumps(v)}" for k, v in sorted(sets.items()))


def world_of(wildcards):
    return world_dir(wildcards.scene, wildcards.condition)


def world_images_of(wildcards):
    return f"{world_of(wildcards)}/images.parquet"


def run_of(wildcards):
    return run_dir(wildcards.scene, wildcards.condition, wildcards.method)


def feature_cache_of(wildcards):
    return f"{DATADIR}/cache/{wildcards.scene}-{wildcards.condition}"


def mapping_runs():
    """(scene, condition, method) of every map; +noise only on config["noise_worlds"] and
    config["noise_methods"] (default: all of each)."""
    noise_worlds = config.get("noise_worlds", config["worlds"])
    noise_methods = config.get("noise_methods", list(config["methods"]))
    return [
        (scene, condition, method)
        for scene in config["worlds"]
        for condition in config.get("conditions", ["clean"])
        if condition != "noise" or scene in noise_worlds
        for method in config["methods"]
        if condition != "noise" or method in noise_methods
    ]


def evaluation_targets():
    return [f"{run_dir(*key)}/evaluation.json" for key in mapping_runs()]


def all_targets():
    """Every map's evaluation and every localization replay (navigation: `snakemake navigate_all`)."""
    return evaluation_targets() + real_evaluation_targets() + replay_targets()


def real_run_dir(name, method):
    return f"{DATADIR}/real-runs/{name}/{method}"


def real_runs():
    """Maps of the posed real collections (config["posed_collections"]), one per method."""
    return [
        real_run_dir(name, method)
        for name in config.get("posed_collections", {})
        for method in config["methods"]
    ]


def real_evaluation_targets():
    return [f"{run}/evaluation.json" for run in real_runs()]


def all_runs():
    return [run_dir(*key) for key in mapping_runs()] + real_runs()


def clean_world_of(wildcards):
    return world_dir(wildcards.scene, "clean")


def noisy_world_of(wildcards):
    return world_dir(wildcards.scene, "noise")


def reports_root(wildcards):
    return config.get("reports_dir", "reports")


def provenance_flags():
    """`--workflow-config FILE [--started-at EPOCH_S]` for the report rules: the report opens with the
    settings of the config that produced it and, when the make target passed `started_at`, states
    the workflow's wall time from its start."""
    flags = f"--workflow-config {shlex.quote(str(CONFIGFILE))}"
    if config.get("started_at"):
        flags += f" --started-at {int(config['started_at'])}"
    return flags


def summary_flag(key):
    """`--summary FILE` for a report rule when config[key] names a file, else nothing."""
    path = config.get(key)
    return f"--summary {shlex.quote(path)}" if path else ""


def features_preset(wildcards):
    """All methods of a benchmark share one feature config: the first method's preset extracts them."""
    return method_spec(next(iter(config["methods"])))["preset"]


def shared_features_marker(wildcards):
    return f"{feature_cache_of(wildcards)}/features-run/images.parquet"


def lead_method(scene, condition):
    """The first method (config order) mapped on a world and condition."""
    return next(m for s, c, m in mapping_runs() if s == scene and c == condition)


def is_lead(wildcards):
    return wildcards.method == lead_method(wildcards.scene, wildcards.condition)


def lead_map_of(wildcards):
    """map_jobs = run: every other map of a world and condition waits for the lead's, so the
    verifications they share (calibration anchors, common candidate pairs) are computed once, by
    the lead, with both cores, and are cache hits for the rest (which then run side by side).
    """
    if is_lead(wildcards):
        return []
    lead = lead_method(wildcards.scene, wildcards.condition)
    return [f"{run_dir(wildcards.scene, wildcards.condition, lead)}/verified.parquet"]


def map_build_threads(wildcards):
    return 2 if is_lead(wildcards) else 1


N_PATHS = int(config.get("paths", {}).get("paths", 5))


def stream_names():
    """Replayed streams: the simulator's continuous stream00.., the node paths path00.. and/or
    their map-view twins view00.. (config["replay_streams"], default [stream])."""
    kinds = config.get("replay_streams", ["stream"])
    names = []
    if "stream" in kinds:
        names += [
            f"stream{k:02d}" for k in range(config.get("sim", {}).get("streams", 3))
        ]
    if "path" in kinds:
        names += [f"path{k:02d}" for k in range(N_PATHS)]
    if "view" in kinds:
        names += [f"view{k:02d}" for k in range(N_PATHS)]
    return names


def node_path_outputs():
    """The outputs of the node_paths rule (path00.. and, unless paths.views is false, view00..)."""
    kinds = ["path"] + (["view"] if config.get("paths", {}).get("views", True) else [])
    return [
        f"{DATADIR}/worlds/{{scene}}/streams/{kind}{k:02d}/frames.parquet"
        for kind in kinds
        for k in range(N_PATHS)
    ]


def path_frames_of(wildcards):
    """A node path's (or map view's) frames.parquet (rule node_paths); nothing for simulator streams."""
    if wildcards.stream.startswith(("path", "view")):
        return [
            f"{world_dir(wildcards.scene)}/streams/{wildcards.stream}/frames.parquet"
        ]
    return []


def stream_dir_of(wildcards):
    return f"{world_dir(wildcards.scene)}/streams/{wildcards.stream}"


def world_json_of(wildcards):
    # the simulate rule writes the streams with the world; world.json stands for all of them
    return f"{world_dir(wildcards.scene)}/world.json"


def replay_maps():
    """(condition, method) of the maps the replay runs on: config["replay_maps"], else all."""
    if "replay_maps" in config:
        return [Path(m).parts for m in config["replay_maps"]]
    return [
        (c, m) for c in config.get("conditions", ["clean"]) for m in config["methods"]
    ]


def replay_methods(kind):
    """Localization methods of clean streams (kind "clean": localize_methods) or of perturbed ones
    (localize_perturbed_methods, default localize_methods)."""
    methods = config.get("localize_methods", ["bpl"])
    if kind == "clean":
        return methods
    return config.get("localize_perturbed_methods", methods)


def replay_jobs(scene, qcond):
    """Localization methods replayed on a world under a query condition: every localize_methods
    entry on clean streams; perturbed streams only on localize_perturbed_worlds (default all)
    with localize_perturbed_methods (default localize_methods)."""
    if qcond == "clean":
        return replay_methods("clean")
    if scene not in config.get("localize_perturbed_worlds", config["worlds"]):
        return []
    return replay_methods("perturbed")


def _query_levels(method):
    """Query-pyramid scales a localization method encodes (its ``-pyrN`` suffix, else the config's)."""
    from pipeline.config import LocalizeConfig
    from pipeline.replay.baselines import split_pyramid

    base, levels = split_pyramid(method)
    if base != method:
        return levels
    return int(
        config.get("localize", {}).get("query_pyramid", LocalizeConfig.query_pyramid)
    )


@functools.cache
def _localize_config():
    """The config's localize section as the typed LocalizeConfig (built once)."""
    from pipeline.config import LocalizeConfig, from_dict

    return from_dict(LocalizeConfig, config.get("localize"), "localize")


def _verify_top(method):
    """The candidates a localization method verifies per frame (0: none)."""
    from pipeline.replay.baselines import method_config

    return method_config(method, _localize_config()).verify_top


def replay_order(scene, qcond):
    """The methods of a world + query condition in the order their caches are filled, the order
    of `pipeline localize` (pipeline.replay.localize.cache_fill_order: guided methods first).
    """
    from pipeline.replay.localize import cache_fill_order

    return cache_fill_order(replay_jobs(scene, qcond), _localize_config())


def query_encoders(wildcards):
    """Pyramid level -> the method whose replay encodes it, for this world + query condition: the
    first method in replay order that needs the level. The query descriptors of a stream +
    condition are cached in the run per scale; the encoders run with both cores (encoding is
    torch on two threads: two encoding jobs side by side take 1.8x as long as one after the
    other) and every other replay of the stream waits for them (then reads the caches).
    """
    first = {}
    for m in replay_order(wildcards.scene, wildcards.qcond):
        for level in range(_query_levels(m)):
            first.setdefault(level, m)
    return first


def query_verifier(wildcards, method):
    """The method whose replay verifies the stream's frames against their nearest candidates for
    ``method`` (the first in replay order with the same verify_top; None when ``method`` verifies
    nothing). The counts are cached in the run; without this wait two replays side by side would
    both compute them."""
    top = _verify_top(method)
    if top <= 0:
        return None
    return next(
        m
        for m in replay_order(wildcards.scene, wildcards.qcond)
        if _verify_top(m) == top
    )


def localize_waits_for(wildcards):
    """The replays this one reads the caches of: the encoders of its query scales and its
    verifier. Each is earlier in replay order, so the waits never form a cycle."""
    first = query_encoders(wildcards)
    waits = {first[k] for k in range(_query_levels(wildcards.loc)) if k in first}
    waits.add(query_verifier(wildcards, wildcards.loc))
    waits -= {wildcards.loc, None}
    run = run_dir(wildcards.scene, wildcards.condition, wildcards.method)
    return [
        f"{run}/localization/{wildcards.stream}__{wildcards.qcond}__{m}.parquet"
        for m in sorted(waits)
    ]


def localize_threads(wildcards):
    """Two cores for a replay that encodes a query scale or verifies (torch extraction), else one."""
    first = query_encoders(wildcards)
    levels = range(_query_levels(wildcards.loc))
    encodes = any(first.get(k) == wildcards.loc for k in levels)
    return (
        2 if encodes or query_verifier(wildcards, wildcards.loc) == wildcards.loc else 1
    )


def localize_output_pattern(wildcards):
    """localize_jobs = stream: the outputs' names with {method}, for `pipeline localize --output`."""
    return f"{run_of(wildcards)}/localization/{wildcards.stream}__{wildcards.qcond}__{{method}}.parquet"


def replay_map_keys():
    """(scene, condition, method) of every map the replay runs on."""
    return [(scene, c, m) for scene in config["worlds"] for c, m in replay_maps()]


def replay_targets():
    return [
        f"{run_dir(scene, condition, method)}/localization/{stream}__{qcond}__{loc}.parquet"
        for scene, condition, method in replay_map_keys()
        for stream in stream_names()
        for qcond in config.get("localize_conditions", ["clean"])
        for loc in replay_jobs(scene, qcond)
    ]


def navigation_targets():
    return [
        f"{run_dir(scene, condition, method)}/navigation/episodes.parquet"
        for scene in config["worlds"]
        for condition in config.get("conditions", ["clean"])
        for method in config["methods"]
    ]


def replay_runs():
    return [run_dir(*key) for key in replay_map_keys()]


# BASS navigation benchmark (workflows/navigation.smk)
NAV = config.get("navigation", {})
NAV_VARIANTS = NAV.get("variants", {"image": {}})
NAV_ABLATIONS = NAV.get("ablations", {})
NAV_DIR = f"{DATADIR}/navigation"


def nav_jobs():
    """(scene, variant) of every navigation job."""
    worlds = NAV.get("worlds", config["worlds"])
    jobs = [(scene, v) for scene in worlds for v in NAV_VARIANTS]
    jobs += [
        (scene, v)
        for scene in NAV.get("ablation_worlds", worlds[:1])
        for v in NAV_ABLATIONS
    ]
    return jobs


def nav_sets(wildcards):
    spec = {**NAV_VARIANTS, **NAV_ABLATIONS}[wildcards.variant]
    return " ".join(
        f"--set navigate.{k}={json.dumps(v)}" for k, v in sorted(spec.items())
    )
