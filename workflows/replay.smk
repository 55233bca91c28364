# Localization replay (BPL, ablations, baselines) of every recorded stream of every world, under
# every query condition, and BASS navigation rollouts. Each rule is one `pipeline localize` or
# `pipeline navigate` call; the query descriptors of a stream + condition are cached inside the
# run (RUN/localization/queries/), so the methods after the first one only replay the filter.
# Streams are the simulator's stream00, stream01, ... (config["sim"]["streams"] of them).
NAV_EPISODES = 10


wildcard_constraints:
    stream="stream[0-9]+",
    condition="[a-z+]+",
    loc="[a-z0-9-]+",


def stream_names():
    return [f"stream{k:02d}" for k in range(config.get("sim", {}).get("streams", 3))]


def localization_file(scene, method, stream, condition, loc):
    return f"{run_dir(scene, method)}/localization/{stream}__{condition}__{loc}.parquet"


def replay_targets():
    return [
        localization_file(scene, method, stream, condition, loc)
        for scene in config["worlds"]
        for method in config["methods"]
        for stream in stream_names()
        for condition in config.get("localize_conditions", ["clean"])
        for loc in config.get("localize_methods", ["bpl"])
    ]


def navigation_targets():
    return [
        f"{run_dir(scene, method)}/navigation/episodes.parquet"
        for scene in config["worlds"]
        for method in config["methods"]
    ]


rule localize:
    input:
        edges=f"{DATADIR}/runs/{{scene}}/{{method}}/edges.parquet",
        frames=f"{DATADIR}/worlds/{{scene}}/streams/{{stream}}/frames.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/localization/{{stream}}__{{condition}}__{{loc}}.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/localize-{{stream}}-{{condition}}-{{loc}}.log",
    params:
        run=run_of,
        world=world_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} localize {params.run} --stream {params.world}/streams/{wildcards.stream} "
        "--condition '{wildcards.condition}' --method {wildcards.loc} --config {params.config} "
        "--output {output} > {log} 2>&1"


rule navigate:
    input:
        edges=f"{DATADIR}/runs/{{scene}}/{{method}}/edges.parquet",
        occupancy=f"{DATADIR}/worlds/{{scene}}/occupancy.npy",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/navigation/episodes.parquet",
        f"{DATADIR}/runs/{{scene}}/{{method}}/navigation/trajectories.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/navigate.log",
    params:
        run=run_of,
        world=world_of,
        config=CONFIGFILE,
        episodes=NAV_EPISODES,
    shell:
        "{PIPELINE} navigate {params.run} --world {params.world} --episodes {params.episodes} "
        "--config {params.config} > {log} 2>&1"
