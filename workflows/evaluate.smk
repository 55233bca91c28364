# Evaluation of every map against its world's ground truth.


rule evaluate:
    input:
        edges=f"{DATADIR}/runs/{{scene}}/{{method}}/edges.parquet",
        gt=f"{DATADIR}/worlds/{{scene}}/gt_edges.parquet",
    output:
        f"{DATADIR}/runs/{{scene}}/{{method}}/metrics.parquet",
        f"{DATADIR}/runs/{{scene}}/{{method}}/evaluation.json",
    log:
        f"{DATADIR}/runs/{{scene}}/{{method}}/logs/evaluate.log",
    params:
        world=world_of,
        run=run_of,
        config=CONFIGFILE,
    shell:
        "{PIPELINE} evaluate {params.run} --gt {params.world} --config {params.config} > {log} 2>&1"
