# Localization replay (BPL, ablations, baselines) of every recorded stream of every world, under
# every query condition (config["localize_conditions"]) and method (config["localize_methods"]),
# and BASS navigation rollouts. Each rule is one `pipeline localize` or `pipeline navigate` call.
# The query descriptors of a stream + query condition are cached inside the run
# (RUN/localization/queries/), so every method after the first one only replays the filter.
# Streams are the simulator's stream00, stream01, ... (config["sim"]["streams"] of them) and
# always come from the clean world, whatever the mapping condition of the run.
REPLAY_RUN = f"{DATADIR}/runs/{{scene}}/{{condition}}/{{method}}"
NAV_EPISODES = 10


wildcard_constraints:
    stream="stream[0-9]+",
    qcond="[a-z+]+",
    loc="[a-z0-9-]+",


def stream_names():
    return [f"stream{k:02d}" for k in range(config.get("sim", {}).get("streams", 3))]


def stream_dir_of(wildcards):
    return f"{world_dir(wildcards.scene)}/streams/{wildcards.stream}"


def world_json_of(wildcards):
    # the simulate rule writes the streams with the world; world.json stands for all of them
    return f"{world_dir(wildcards.scene)}/world.json"


def clean_world_of(wildcards):
    return world_dir(wildcards.scene)


def replay_targets():
    return [
        f"{run_dir(scene, condition, method)}/localization/{stream}__{qcond}__{loc}.parquet"
        for scene in config["worlds"]
        for condition in config.get("conditions", ["clean"])
        for method in config["methods"]
        for stream in stream_names()
        for qcond in config.get("localize_conditions", ["clean"])
        for loc in config.get("localize_methods", ["bpl"])
    ]


def navigation_targets():
    return [
        f"{run_dir(scene, condition, method)}/navigation/episodes.parquet"
        for scene in config["worlds"]
        for condition in config.get("conditions", ["clean"])
        for method in config["methods"]
    ]


rule localize:
    input:
        edges=f"{REPLAY_RUN}/edges.parquet",
        world=world_json_of,
    output:
        f"{REPLAY_RUN}/localization/{{stream}}__{{qcond}}__{{loc}}.parquet",
    log:
        f"{REPLAY_RUN}/logs/localize-{{stream}}-{{qcond}}-{{loc}}.log",
    params:
        run=run_of,
        stream=stream_dir_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} localize {params.run} --stream {params.stream} --condition '{wildcards.qcond}' "
        "--method {wildcards.loc} --config {params.config} --output {output} > {log} 2>&1"


rule navigate:
    input:
        edges=f"{REPLAY_RUN}/edges.parquet",
    output:
        f"{REPLAY_RUN}/navigation/episodes.parquet",
        f"{REPLAY_RUN}/navigation/trajectories.parquet",
    log:
        f"{REPLAY_RUN}/logs/navigate.log",
    params:
        run=run_of,
        world=clean_world_of,
        config=CONFIGFILE,
        episodes=NAV_EPISODES,
    shell:
        "{PIPELINE} navigate {params.run} --world {params.world} --episodes {params.episodes} "
        "--config {params.config} > {log} 2>&1"
