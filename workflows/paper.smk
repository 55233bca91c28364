# The paper's mapping benchmark: every world x condition x method, evaluated, then one report.
# `make paper` (workflows/config/paper.yaml) and `make paper-small` (paper-small.yaml).
REPORT = f"{config.get('reports_dir', 'reports')}/{config.get('report_name', 'paper')}"


def all_runs():
    return [
        run_dir(scene, condition, method)
        for scene in config["worlds"]
        for condition in config.get("conditions", ["clean"])
        for method in config["methods"]
    ]


rule paper:
    input:
        all_targets(),
    output:
        f"{REPORT}/README.md",
        f"{REPORT}/index.html",
    log:
        f"{DATADIR}/logs/report-{config.get('report_name', 'paper')}.log",
    params:
        name=config.get("report_name", "paper"),
        root=config.get("reports_dir", "reports"),
        runs=all_runs(),
    shell:
        "{PIPELINE} report {params.name} {params.runs} --out-root {params.root} "
        "--title 'Mapping benchmark ({params.name})' > {log} 2>&1"
