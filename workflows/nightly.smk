# Nightly builds of a plain photo folder: `snakemake nightly --config images=DIR run=RUN --cores 2`
# (or --configfile workflows/config/nightly.yaml). Each night is one `pipeline build` on the same RUN
# (only new work: docs/nightly.md), then `pipeline gc RUN` when nightly_gc is true. The flag files
# RUN/logs/nightly/<date>.{build,gc}.done make one night one job; --forcerun nightly_build reruns it.
# Without images and run in the config there are no nightly rules.
import datetime as _dt

if config.get("images") and config.get("run"):
    NIGHT = _dt.date.today().isoformat()
    NIGHTLY_RUN = config["run"]

    rule nightly_build:
        output:
            touch(f"{NIGHTLY_RUN}/logs/nightly/{NIGHT}.build.done"),
        log:
            f"{NIGHTLY_RUN}/logs/nightly/{NIGHT}.build.log",
        conda:
            CONDA_ENV
        threads: 2
        params:
            pipeline=PIPELINE,
            images=config["images"],
            run=NIGHTLY_RUN,
            preset=config.get("nightly_preset", "fast"),
        shell:
            "{params.pipeline} build {params.images} --out {params.run} --preset {params.preset} "
            "--set build.verify.workers={threads} > {log} 2>&1"

    rule nightly_gc:
        input:
            f"{NIGHTLY_RUN}/logs/nightly/{NIGHT}.build.done",
        output:
            touch(f"{NIGHTLY_RUN}/logs/nightly/{NIGHT}.gc.done"),
        log:
            f"{NIGHTLY_RUN}/logs/nightly/{NIGHT}.gc.log",
        conda:
            CONDA_ENV
        params:
            pipeline=PIPELINE,
            run=NIGHTLY_RUN,
            gc=config.get("nightly_gc", True),
        shell:
            "if [ {params.gc} = True ]; then {params.pipeline} gc {params.run} > {log} 2>&1; "
            "else echo 'nightly_gc: false' > {log}; fi"

    rule nightly:
        input:
            f"{NIGHTLY_RUN}/logs/nightly/{NIGHT}.gc.done",
