# Posed real collections (config["posed_collections"]: name -> {kind, source, images}): ground truth
# from the camera poses (`pipeline posegt`), one map per method (`pipeline build`), evaluated like
# the worlds. Their runs join the paper report as category "other", outside the worlds' means.
REAL = f"{DATADIR}/real/{{real}}"
REAL_RUN = real_run_dir("{real}", "{method}")


wildcard_constraints:
    real="[A-Za-z0-9_-]+",


rule real_posegt:
    output:
        f"{REAL}/images.parquet",
        f"{REAL}/gt_edges.parquet",
    log:
        f"{DATADIR}/logs/posegt-{{real}}.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        kind=lambda wc: config["posed_collections"][wc.real]["kind"],
        source=lambda wc: config["posed_collections"][wc.real]["source"],
        images=lambda wc: (
            f"--images {config['posed_collections'][wc.real]['images']}"
            if config["posed_collections"][wc.real].get("images")
            else ""
        ),
        out=lambda wc, output: Path(output[0]).parent,
        config=CONFIGFILE,
    shell:
        "{params.pipeline} posegt {params.kind} {params.source} --out {params.out} {params.images} "
        "--config {params.config} > {log} 2>&1"


rule real_build:
    input:
        f"{REAL}/images.parquet",
    output:
        f"{REAL_RUN}/edges.parquet",
    log:
        f"{REAL_RUN}/logs/build.log",
    conda:
        CONDA_ENV
    threads: 2
    params:
        pipeline=PIPELINE,
        dataset=lambda wc, input: Path(input[0]).parent,
        run=lambda wc, output: Path(output[0]).parent,
        preset=preset_of,
        overrides=overrides_of,
        cache=f"{DATADIR}/cache/real-{{real}}",
        config=CONFIGFILE,
    shell:
        "{params.pipeline} build {params.dataset} --out {params.run} --preset {params.preset} "
        "--feature-cache {params.cache}/features --verify-cache {params.cache}/verify --config {params.config} "
        "--set build.verify.workers={threads} {params.overrides} > {log} 2>&1"


rule real_evaluate:
    input:
        f"{REAL_RUN}/edges.parquet",
    output:
        f"{REAL_RUN}/metrics.parquet",
        f"{REAL_RUN}/evaluation.json",
    log:
        f"{REAL_RUN}/logs/evaluate.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        dataset=lambda wc: f"{DATADIR}/real/{wc.real}",
        run=lambda wc, input: Path(input[0]).parent,
        config=CONFIGFILE,
    shell:
        "{params.pipeline} evaluate {params.run} --gt {params.dataset} --config {params.config} > {log} 2>&1"
