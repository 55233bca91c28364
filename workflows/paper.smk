# The paper's mapping benchmark: every world x condition x method, evaluated, then one report.
# `make paper` (workflows/config/paper.yaml) and `make paper-small` (paper-small.yaml).
REPORT = f"{config.get('reports_dir', 'reports')}/{config.get('report_name', 'paper')}"


rule paper:
    input:
        evaluation_targets(),
        real_evaluation_targets(),
    output:
        f"{REPORT}/README.md",
        f"{REPORT}/index.html",
    log:
        f"{DATADIR}/logs/report-{config.get('report_name', 'paper')}.log",
    conda:
        CONDA_ENV
    params:
        pipeline=PIPELINE,
        summary=summary_flag("report_summary"),
        provenance=provenance_flags(),
        name=config.get("report_name", "paper"),
        root=reports_root,
        runs=all_runs(),
    shell:
        "{params.pipeline} report {params.name} {params.runs} --out-root {params.root} {params.summary} {params.provenance} "
        "--title 'Mapping benchmark ({params.name})' > {log} 2>&1"
