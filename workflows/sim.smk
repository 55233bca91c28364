# Simulated worlds: one dataset directory per scene (python -m pipeline simulate).
# Image size, world scale and stream settings come from config["sim"] (defaults as in SimConfig).
SIM = config.get("sim", {})


rule simulate:
    output:
        images=f"{DATADIR}/worlds/{{scene}}/images.parquet",
        nodes=f"{DATADIR}/worlds/{{scene}}/nodes.parquet",
        gt_edges=f"{DATADIR}/worlds/{{scene}}/gt_edges.parquet",
        occupancy=f"{DATADIR}/worlds/{{scene}}/occupancy.npy",
        world=f"{DATADIR}/worlds/{{scene}}/world.json",
    log:
        f"{DATADIR}/logs/simulate/{{scene}}.log",
    conda:
        CONDA_ENV
    threads: 1
    params:
        pipeline=PIPELINE,
        out=f"{DATADIR}/worlds/{{scene}}",
        width=SIM.get("width", 640),
        height=SIM.get("height", 360),
        scale=SIM.get("scale", 1.0),
        streams=SIM.get("streams", 3),
        stream_frames=SIM.get("stream_frames", 200),
        config=CONFIGFILE,
    shell:
        "{params.pipeline} simulate --scene {wildcards.scene} --out {params.out} --config {params.config} "
        "--width {params.width} --height {params.height} --scale {params.scale} "
        "--streams {params.streams} --stream-frames {params.stream_frames} > {log} 2>&1"


rule node_paths:
    input:
        world=f"{DATADIR}/worlds/{{scene}}/world.json",
    output:
        node_path_outputs(),
    log:
        f"{DATADIR}/logs/paths/{{scene}}.log",
    conda:
        CONDA_ENV
    threads: 1
    params:
        pipeline=PIPELINE,
        world=lambda wildcards, input: str(Path(input.world).parent),
        config=CONFIGFILE,
    shell:
        "{params.pipeline} paths {params.world} --config {params.config} > {log} 2>&1"
