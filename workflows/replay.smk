# Localization replay (BPL, ablations, baselines) of every recorded stream of every world, under
# every query condition (config["localize_conditions"]) and method (config["localize_methods"]),
# and BASS navigation rollouts. Each rule is one `pipeline localize` or `pipeline navigate` call:
# one replay per job (config["localize_jobs"] = "method", the default) or every method of one
# stream + query condition per job ("stream").
# The query descriptors of a stream + query condition are cached inside the run
# (RUN/localization/queries/, one file per pyramid scale): the first method that needs a scale
# encodes it with both cores, the other methods wait for it and only replay the filter
# (common.smk: query_encoders).
# Streams are the simulator's stream00, stream01, ... (config["sim"]["streams"] of them) and/or
# the node paths path00, ... and their map-view twins view00, ... (config["paths"]["paths"], rule
# node_paths; config["replay_streams"] picks the kinds) and always come from the clean world,
# whatever the mapping condition of the run.
REPLAY_RUN = f"{DATADIR}/runs/{{scene}}/{{condition}}/{{method}}"


wildcard_constraints:
    stream="(stream|path|view)[0-9]+",
    qcond="[a-z+]+",
    loc="[a-z0-9-]+",


LOCALIZE = (
    "{params.pipeline} localize {params.run} --stream {params.stream} --condition '{wildcards.qcond}' "
    "--method {params.methods} --config {params.config} --output '{params.output}' > {log} 2>&1"
)
LOCALIZE_JOBS = config.get("localize_jobs", "method")


if LOCALIZE_JOBS == "method":

    rule localize:
        input:
            edges=f"{REPLAY_RUN}/edges.parquet",
            world=world_json_of,
            frames=path_frames_of,
            encoded=localize_waits_for,
        output:
            f"{REPLAY_RUN}/localization/{{stream}}__{{qcond}}__{{loc}}.parquet",
        log:
            f"{REPLAY_RUN}/logs/localize-{{stream}}-{{qcond}}-{{loc}}.log",
        conda:
            CONDA_ENV
        threads: localize_threads
        params:
            pipeline=PIPELINE,
            run=run_of,
            stream=stream_dir_of,
            config=CONFIGFILE,
            methods=lambda wildcards: wildcards.loc,
            output=lambda wildcards, output: output[0],
        shell:
            LOCALIZE

else:
    # localize_jobs = stream: one job per stream + query condition replays every method of it in
    # one process (the clean streams' methods and the perturbed streams' methods are two rules,
    # as their output lists differ); it encodes each query scale once, with both cores.
    LOCALIZE_OUT = f"{REPLAY_RUN}/localization/{{stream}}__{{qcond}}__{{loc}}.parquet"

    rule localize_clean:
        input:
            edges=f"{REPLAY_RUN}/edges.parquet",
            world=world_json_of,
            frames=path_frames_of,
        output:
            expand(LOCALIZE_OUT, loc=replay_methods("clean"), allow_missing=True),
        log:
            f"{REPLAY_RUN}/logs/localize-{{stream}}-{{qcond}}.log",
        wildcard_constraints:
            qcond="clean",
        conda:
            CONDA_ENV
        threads: 2
        params:
            pipeline=PIPELINE,
            run=run_of,
            stream=stream_dir_of,
            config=CONFIGFILE,
            methods=",".join(replay_methods("clean")),
            output=localize_output_pattern,
        shell:
            LOCALIZE

    use rule localize_clean as localize_perturbed with:
        output:
            expand(LOCALIZE_OUT, loc=replay_methods("perturbed"), allow_missing=True),
        wildcard_constraints:
            qcond="(?!clean)[a-z+]+",
        params:
            pipeline=PIPELINE,
            run=run_of,
            stream=stream_dir_of,
            config=CONFIGFILE,
            methods=",".join(replay_methods("perturbed")),
            output=localize_output_pattern,


rule navigate:
    input:
        edges=f"{REPLAY_RUN}/edges.parquet",
    output:
        f"{REPLAY_RUN}/navigation/episodes.parquet",
        f"{REPLAY_RUN}/navigation/trajectories.parquet",
    log:
        f"{REPLAY_RUN}/logs/navigate.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        run=run_of,
        world=clean_world_of,
        config=CONFIGFILE,
        episodes=config.get("navigate_episodes", 10),
    shell:
        "{params.pipeline} navigate {params.run} --world {params.world} --episodes {params.episodes} "
        "--config {params.config} > {log} 2>&1"


rule localization_report:
    input:
        replay_targets(),
    output:
        f"{config.get('reports_dir', 'reports')}/localization/{config.get('report_name', 'paper')}/README.md",
    log:
        f"{DATADIR}/logs/localization-report-{config.get('report_name', 'paper')}.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        summary=summary_flag("localization_summary"),
        provenance=provenance_flags(),
        name=config.get("report_name", "paper"),
        root=lambda wildcards: f"{reports_root(wildcards)}/localization",
        runs=replay_runs(),
    shell:
        "{params.pipeline} report {params.name} {params.runs} --localization --out-root {params.root} {params.summary} {params.provenance} "
        "--title 'Localization replay ({params.name})' > {log} 2>&1"
