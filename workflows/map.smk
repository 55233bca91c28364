# RAVEL mapping. config["map_jobs"] = "stage" (default): one rule per stage, each running
# `pipeline build --until STAGE` (earlier stages are already fresh and skip), so every step is also a
# command a user can run by hand. "run": one job per map (`map_build`, all stages in one process),
# for benchmarks with hundreds of maps where starting a process per stage costs more than the
# light stages themselves (docs/architecture.md). Same artifacts either way. All methods of one
# world and condition share one feature cache and one verification cache (content-addressed).
RUN = f"{DATADIR}/runs/{{scene}}/{{condition}}/{{method}}"
MAP_JOBS = config.get("map_jobs", "stage")
# The command of every map rule: `build` of one run up to params.until (the stage rules, map_build
# and map_export differ only in that and in their outputs). --force: the workflow owns its run
# directories, so when a method's config changed (an edited config, a new default after an
# upgrade) and Snakemake reruns the job, `build` brings the run up to date instead of refusing a
# directory built with another config; each stage still redoes only what its own hash says.
MAP_BUILD = (
    "{params.pipeline} build {params.world} --out {params.run} --force --preset {params.preset} "
    "--feature-cache {params.cache}/features --verify-cache {params.cache}/verify --config {params.config} "
    "--set build.verify.workers={threads} {params.overrides} --until {params.until} > {log} 2>&1"
)


rule shared_features:
    input:
        world_images_of,
    output:
        f"{DATADIR}/cache/{{scene}}-{{condition}}/features-run/images.parquet",
    log:
        f"{DATADIR}/cache/{{scene}}-{{condition}}/features.log",
    conda:
        CONDA_ENV
    threads: 2
    params:
        pipeline=PIPELINE,
        world=world_of,
        run=f"{DATADIR}/cache/{{scene}}-{{condition}}/features-run",
        preset=features_preset,
        cache=feature_cache_of,
        config=CONFIGFILE,
    shell:
        "{params.pipeline} build {params.world} --out {params.run} --force --preset {params.preset} "
        "--feature-cache {params.cache}/features --config {params.config} --until features > {log} 2>&1"


if MAP_JOBS == "stage":

    rule map_ingest:
        input:
            world_images_of,
            shared_features_marker,
        output:
            f"{RUN}/images.parquet",
        log:
            f"{RUN}/logs/ingest.log",
        conda:
            CONDA_ENV
        threads: 1
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="ingest",
        shell:
            MAP_BUILD

    use rule map_ingest as map_describe with:
        input:
            f"{RUN}/images.parquet",
        output:
            f"{RUN}/descriptors.parquet",
        log:
            f"{RUN}/logs/describe.log",
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="describe",

    use rule map_ingest as map_calibrate with:
        input:
            f"{RUN}/descriptors.parquet",
        output:
            f"{RUN}/calibration.json",
            f"{RUN}/calibration_samples.parquet",
        log:
            f"{RUN}/logs/calibrate.log",
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="calibrate",

    use rule map_ingest as map_retrieve with:
        input:
            f"{RUN}/calibration.json",
        output:
            f"{RUN}/candidates.parquet",
        log:
            f"{RUN}/logs/retrieve.log",
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="retrieve",

    use rule map_ingest as map_verify with:
        input:
            f"{RUN}/candidates.parquet",
        output:
            f"{RUN}/verified.parquet",
        log:
            f"{RUN}/logs/verify.log",
        threads: 2
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="verify",

    # --until bridge: prune, then the bridge pass (retrieval.bridge_k > 0; skipped when 0), both
    # writing edges.parquet and graph_stats.json, so one rule owns them.
    use rule map_ingest as map_prune with:
        input:
            f"{RUN}/verified.parquet",
        output:
            f"{RUN}/edges.parquet",
            f"{RUN}/graph_stats.json",
        log:
            f"{RUN}/logs/prune.log",
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="bridge",

else:

    rule map_build:
        input:
            world_images_of,
            shared_features_marker,
            lead_map_of,
        output:
            f"{RUN}/images.parquet",
            f"{RUN}/descriptors.parquet",
            f"{RUN}/calibration.json",
            f"{RUN}/calibration_samples.parquet",
            f"{RUN}/candidates.parquet",
            f"{RUN}/verified.parquet",
            f"{RUN}/edges.parquet",
            f"{RUN}/graph_stats.json",
        log:
            f"{RUN}/logs/build.log",
        conda:
            CONDA_ENV
        threads: map_build_threads
        params:
            pipeline=PIPELINE,
            world=world_of,
            run=run_of,
            preset=preset_of,
            overrides=overrides_of,
            cache=feature_cache_of,
            config=CONFIGFILE,
            until="bridge",
        shell:
            MAP_BUILD


rule map_export:
    input:
        f"{RUN}/edges.parquet",
    output:
        f"{RUN}/colmap/database.db",
    log:
        f"{RUN}/logs/export.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        world=world_of,
        run=run_of,
        preset=preset_of,
        overrides=overrides_of,
        cache=feature_cache_of,
        config=CONFIGFILE,
        until="export",
    shell:
        MAP_BUILD


rule perturb_world:
    input:
        f"{DATADIR}/worlds/{{scene}}/images.parquet",
    output:
        f"{DATADIR}/worlds-noise/{{scene}}/images.parquet",
    log:
        f"{DATADIR}/worlds-noise/{{scene}}.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        world=clean_world_of,
        out=noisy_world_of,
    shell:
        "{params.pipeline} perturb {params.world} --out {params.out} > {log} 2>&1"
