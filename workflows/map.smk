# RAVEL mapping, one rule per stage. Each rule runs `pipeline build --until STAGE`: earlier stages
# are already fresh and skip in milliseconds, so every step stays runnable without Snakemake.


rule map_ingest:
    input:
        f"{DATADIR}/worlds/{{scene}}/images.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/images.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/ingest.log",
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --until ingest > {log} 2>&1"


rule map_describe:
    input:
        f"{DATADIR}/runs/{{scene}}/{{method}}/images.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/descriptors.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/describe.log",
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --until descriptors > {log} 2>&1"


rule map_calibrate:
    input:
        f"{DATADIR}/runs/{{scene}}/{{method}}/descriptors.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/calibration.json",
        f"{DATADIR}/runs/{{scene}}/{{method}}/calibration_samples.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/calibrate.log",
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --until calibrate > {log} 2>&1"


rule map_retrieve:
    input:
        f"{DATADIR}/runs/{{scene}}/{{method}}/calibration.json",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/candidates.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/retrieve.log",
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --until retrieval > {log} 2>&1"


rule map_verify:
    input:
        f"{DATADIR}/runs/{{scene}}/{{method}}/candidates.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/verified.parquet",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/verify.log",
    threads: 2
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --set build.verify.workers={threads} --until verify > {log} 2>&1"


rule map_prune:
    input:
        f"{DATADIR}/runs/{{scene}}/{{method}}/verified.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/edges.parquet",
        f"{DATADIR}/runs/{{scene}}/{{method}}/graph_stats.json",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/prune.log",
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --until graph > {log} 2>&1"


rule map_export:
    input:
        f"{DATADIR}/runs/{{scene}}/{{method}}/edges.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/colmap/database.db",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/export.log",
    params:
        world=world_of,
        run=run_of,
        preset=preset_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} build {params.world} --out {params.run} --preset {params.preset} "
        "--config {params.config} --only export > {log} 2>&1"
