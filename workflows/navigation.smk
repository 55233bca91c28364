# BASS navigation benchmark (`make paper-navigation` -> reports/navigation/): closed-loop rollouts
# on the RAVEL maps of the mapping benchmark (clean/ravel), one `pipeline navigate` job per world
# and variant. config["navigation"]: episodes per job, the main variants (every world) and the
# ablations (config["navigation"]["ablation_worlds"]); a variant is a set of navigate.* fields.
wildcard_constraints:
    variant="[a-z0-9-]+",


rule navigate_variant:
    input:
        edges=f"{DATADIR}/runs/{{scene}}/clean/ravel/edges.parquet",
        world=f"{DATADIR}/worlds/{{scene}}/world.json",
    output:
        f"{NAV_DIR}/{{scene}}/{{variant}}/episodes.parquet",
        f"{NAV_DIR}/{{scene}}/{{variant}}/trajectories.parquet",
        f"{NAV_DIR}/{{scene}}/{{variant}}/summary.json",
    log:
        f"{DATADIR}/logs/navigation/{{scene}}-{{variant}}.log",
    conda:
        CONDA_ENV
    threads: 2
    params:
        pipeline=PIPELINE,
        run=lambda wildcards, input: str(Path(input.edges).parent),
        world=lambda wildcards, input: str(Path(input.world).parent),
        out=lambda wildcards, output: str(Path(output[0]).parent),
        episodes=NAV.get("episodes", 20),
        sets=nav_sets,
        config=CONFIGFILE,
    shell:
        "{params.pipeline} navigate {params.run} --world {params.world} --episodes {params.episodes} "
        "--out {params.out} --config {params.config} {params.sets} > {log} 2>&1"


rule navigation_report:
    input:
        [f"{NAV_DIR}/{scene}/{v}/summary.json" for scene, v in nav_jobs()],
    output:
        f"{config.get('reports_dir', 'reports')}/{NAV.get('report', 'navigation')}/results.md",
    log:
        f"{DATADIR}/logs/navigation/report.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        out=lambda wildcards, output: str(Path(output[0]).parent),
        worlds=lambda wildcards: " ".join(
            f"--world {DATADIR}/worlds/{s}"
            for s in NAV.get("worlds", config["worlds"])
        ),
        dirs=lambda wildcards, input: " ".join(str(Path(p).parent) for p in input),
    shell:
        "{params.pipeline} navreport {params.dirs} --out {params.out} {params.worlds} > {log} 2>&1"
