# BASS navigation benchmark (`make paper-navigation` -> reports/navigation/): closed-loop rollouts
# on the RAVEL maps of the mapping benchmark (clean/ravel), one `pipeline navigate` job per world
# and variant. config["navigation"]: episodes per job, the main variants (every world) and the
# ablations (config["navigation"]["ablation_worlds"]); a variant is a set of navigate.* fields.
NAV = config.get("navigation", {})
NAV_VARIANTS = NAV.get("variants", {"image": {}})
NAV_ABLATIONS = NAV.get("ablations", {})
NAV_DIR = f"{DATADIR}/navigation"


wildcard_constraints:
    variant="[a-z0-9-]+",


def nav_jobs():
    """(scene, variant) of every navigation job."""
    worlds = NAV.get("worlds", config["worlds"])
    jobs = [(scene, v) for scene in worlds for v in NAV_VARIANTS]
    jobs += [
        (scene, v)
        for scene in NAV.get("ablation_worlds", worlds[:1])
        for v in NAV_ABLATIONS
    ]
    return jobs


def nav_sets(wildcards):
    spec = {**NAV_VARIANTS, **NAV_ABLATIONS}[wildcards.variant]
    return " ".join(
        f"--set navigate.{k}={json.dumps(v)}" for k, v in sorted(spec.items())
    )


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
        run=f"{DATADIR}/runs/{{scene}}/clean/ravel",
        world=f"{DATADIR}/worlds/{{scene}}",
        out=f"{NAV_DIR}/{{scene}}/{{variant}}",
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
        out=f"{config.get('reports_dir', 'reports')}/{NAV.get('report', 'navigation')}",
        worlds=lambda wildcards: " ".join(
            f"--world {DATADIR}/worlds/{s}"
            for s in NAV.get("worlds", config["worlds"])
        ),
        dirs=" ".join(f"{NAV_DIR}/{scene}/{v}" for scene, v in nav_jobs()),
    shell:
        "{params.pipeline} navreport {params.dirs} --out {params.out} {params.worlds} > {log} 2>&1"
