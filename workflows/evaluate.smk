# Evaluation of every map against its world's ground truth.


rule evaluate:
    input:
        edges=f"{RUN}/edges.parquet",
        gt=f"{DATADIR}/worlds/{{scene}}/gt_edges.parquet",
    output:
        f"{RUN}/metrics.parquet",
        f"{RUN}/evaluation.json",
    log:
        f"{RUN}/logs/evaluate.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        world=world_of,
        run=run_of,
        config=CONFIGFILE,
    shell:
        "{params.pipeline} evaluate {params.run} --gt {params.world} --config {params.config} > {log} 2>&1"
