"""Command line: ``python -m pipeline <command> ...`` (also the ``pipeline`` console script).

Every command has ``--help``. Stage modules are imported lazily so ``--help`` is instant and a
command whose stage is missing says so (exit 2) instead of pretending. Bad input ends with one
line ``error: <file>: <reason>`` and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import NotImplementedStage, UserError

__all__ = ["main", "make_parser"]

log = logging.getLogger("pipeline.cli")


def _stage(module: str, attr: str, command: str) -> Callable[..., Any]:
    """Import ``module.attr`` lazily; a missing stage module is a clear 'not implemented' error."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module or module.startswith(exc.name + ".")):
            raise NotImplementedStage(command) from None
        raise
    fn = getattr(mod, attr, None)
    if fn is None:
        raise NotImplementedStage(command)
    return fn


def _config_sections(args: argparse.Namespace) -> dict[str, Any]:
    from pipeline.config import apply_overrides, load_yaml

    data: dict[str, Any] = load_yaml(args.config) if getattr(args, "config", None) else {}
    sets = getattr(args, "set", None) or []
    return apply_overrides(data, sets) if sets else data


def _section_config(args: argparse.Namespace, section: str, cls: type, flags: tuple[str, ...] = ()) -> Any:
    """``cls`` from the config file's ``section``, with the command-line ``flags`` that were given on top."""
    from pipeline.config import from_dict

    values = dict(_config_sections(args).get(section, {}))
    for key in flags:
        if getattr(args, key) is not None:
            values[key] = getattr(args, key)
    return from_dict(cls, values, section)


# ---------------------------------------------------------------------------------------- commands


def cmd_simulate(args: argparse.Namespace) -> int:
    from pipeline.config import SimConfig

    cfg = _section_config(args, "sim", SimConfig, ("seed", "width", "height", "scale", "streams", "stream_frames"))
    fn = _stage("pipeline.sim.dataset", "main", "simulate")
    out = fn(cfg, args.scene, Path(args.out))
    print(f"world {args.scene} written to {out}")
    return 0


def cmd_paths(args: argparse.Namespace) -> int:
    from pipeline.config import PathsConfig

    cfg = _section_config(args, "paths", PathsConfig, ("paths", "nodes", "seed"))
    fn = _stage("pipeline.sim.paths", "main", "paths")
    out = fn(cfg, Path(args.world))
    print(f"{len(out)} node path(s) written to {Path(args.world) / 'streams'}")
    return 0


def cmd_perturb(args: argparse.Namespace) -> int:
    from pipeline.sim import perturb

    out = perturb.main(Path(args.dataset), Path(args.out), seed=args.seed)
    print(f"+noise copy written to {out}")
    return 0


def cmd_build(args: argparse.Namespace) -> int:
    from pipeline.config import build_config
    from pipeline.mapping import build

    sections = _config_sections(args)
    cfg = build_config(args.preset, sections.get("build", {}))
    layout = build.main(
        cfg,
        Path(args.source),
        Path(args.out),
        force=args.force,
        only=args.only,
        until=args.until,
        scheduler=args.scheduler,
        feature_cache=Path(args.feature_cache) if args.feature_cache else None,
        verify_cache=Path(args.verify_cache) if args.verify_cache else None,
        recalibrate=args.recalibrate,
        calibration_file=Path(args.calibration) if args.calibration else None,
    )
    if args.only is None and args.until is None:
        build.print_summary(layout)
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:

    from pipeline.config import ReconstructConfig
    from pipeline.mapping.build import run_lock

    cfg = _section_config(args, "reconstruct", ReconstructConfig)
    fn = _stage("pipeline.mapping.export", "reconstruct", "reconstruct")
    run = _existing_run(args.run)
    with run_lock(run):
        out = fn(run, threads=args.threads, cfg=cfg)
    print(f"reconstruction written to {out}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from pipeline.artifacts import DatasetLayout
    from pipeline.config import EvaluateConfig

    cfg = _section_config(args, "evaluate", EvaluateConfig)
    fn = _stage("pipeline.evaluate", "main", "evaluate")
    gt = Path(args.gt)
    if not (gt / "images.parquet").is_file():
        raise UserError(gt / "images.parquet", "ground-truth dataset has no images.parquet")
    from pipeline.mapping.build import run_lock

    run = _existing_run(args.run)
    with run_lock(run):
        out = fn(cfg, run, DatasetLayout(gt))
    _print_json_summary(out)
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    from pipeline.mapping import gc

    report = gc.main(_existing_run(args.run), dry_run=args.dry_run)
    print(gc.format_report(report))
    return 0


def cmd_posegt(args: argparse.Namespace) -> int:
    from pipeline.config import EvaluateConfig

    cfg = _section_config(args, "evaluate", EvaluateConfig)
    mod = "pipeline.evaluate.posegt"
    src, out = Path(args.source), Path(args.out)
    if args.kind == "kitti":
        res = _stage(mod, "main_kitti", "posegt")(src, out, cfg)
    else:
        if not args.images:
            raise UserError("--images", f"'posegt {args.kind}' needs --images DIR (the photos the poses belong to)")
        if args.kind == "colmap":
            fn = _stage(mod, "main_colmap", "posegt")
            res = fn(src, Path(args.images), out, cfg, min_shared_points=args.min_shared_points)
        else:
            res = _stage(mod, "main_csv", "posegt")(src, Path(args.images), out, cfg)
    print(f"pose ground truth written to {res}")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    from pipeline.config import LocalizeConfig

    cfg = _section_config(args, "localize", LocalizeConfig)
    fn = _stage("pipeline.replay.localize", "main_methods", "localize")
    methods = [m.strip() for m in args.method.split(",")]
    outs = fn(cfg, _existing_run(args.run), Path(args.stream), args.condition, methods, args.output)
    for out in outs:
        print(f"localization written to {out}")
    return 0


def cmd_navigate(args: argparse.Namespace) -> int:
    from pipeline.artifacts import DatasetLayout
    from pipeline.config import LocalizeConfig, NavigateConfig

    cfg = _section_config(args, "navigate", NavigateConfig)
    loc = _section_config(args, "localize", LocalizeConfig)
    goal = Path(args.goal_image) if args.goal_image else None
    if args.stream:
        if goal is None:
            raise UserError("--stream", "a replay on a recorded stream needs --goal-image")
        fn = _stage("pipeline.replay.navigation", "replay_stream", "navigate")
        out = fn(cfg, loc, _existing_run(args.run), Path(args.stream), goal, Path(args.out) if args.out else None)
        print(f"BASS replay written to {out}")
        return 0
    if not args.world:
        raise UserError("--world", "needed for simulated rollouts (or --stream + --goal-image for a replay)")
    fn = _stage("pipeline.replay.navigation", "main", "navigate")
    out_dir = Path(args.out) if args.out else None
    out = fn(cfg, loc, _existing_run(args.run), DatasetLayout(Path(args.world)), args.episodes, out_dir, goal)
    print(f"navigation episodes written to {out}")
    return 0


def cmd_navreport(args: argparse.Namespace) -> int:
    fn = _stage("pipeline.report.navigation", "main", "navreport")
    worlds = [Path(w) for w in args.world or []]
    out = fn([Path(d) for d in args.dirs], Path(args.out), worlds, not args.no_figures)
    print(f"navigation report written to {out}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    runs = [Path(r) for r in args.runs]
    for r in runs:
        _existing_run(r)
    meta: dict = {"command": " ".join(["python -m pipeline", *sys.argv[1:]])}
    if args.note:
        meta["notes"] = " ".join(args.note)
    if args.summary:
        path = Path(args.summary)
        try:
            text = path.read_text()
        except OSError as exc:
            raise UserError(path, f"cannot read the summary: {exc.strerror or exc}") from None
        meta["summary"] = [p.strip() for p in text.split("\n\n") if p.strip()]
    if args.workflow_config:
        import os

        import yaml

        path = Path(args.workflow_config)
        try:
            settings = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise UserError(path, f"cannot read the workflow config: {exc}") from None
        shown = Path(os.path.relpath(path.resolve(), Path.cwd())) if path.is_absolute() else path
        meta["workflow_config"] = {"path": str(shown), "settings": settings}
    if args.started_at is not None:
        import datetime as _dt

        started = _dt.datetime.fromtimestamp(args.started_at, _dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
        meta["wall_time_s"] = round(time.time() - args.started_at, 1)
        meta["wall_time_source"] = f"this workflow run, from its start ({started}) to this report"
    if args.wall_time is not None:
        meta["wall_time_s"] = args.wall_time
        meta["wall_time_source"] = "the run behind the report, as given with --wall-time"
    if args.localization:
        if args.gt:
            raise UserError("--gt", "the localization report reads the ground truth the replays recorded; drop --gt")
        fn = _stage("pipeline.report.localization", "main", "report")
        out = fn(
            args.name, runs, out_root=Path(args.out_root or "reports/localization"), title=args.title or "", meta=meta
        )
    else:
        fn = _stage("pipeline.report", "main", "report")
        out = fn(
            args.name,
            runs,
            out_root=Path(args.out_root or "reports"),
            title=args.title or "",
            gt=[Path(g) for g in args.gt] if args.gt else None,
            meta=meta,
        )
    print(f"report written to {out}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline.report import inspect as insp

    return insp.main(Path(args.run), as_json=args.json)


def cmd_timings(args: argparse.Namespace) -> int:
    from pipeline.report import timings

    print(timings.main(Path(args.workdir), out_dir=args.out, title=args.title, group=args.group), end="")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipeline import demo

    return demo.main(Path(args.out), scene=args.scene, preset=args.preset, fresh=args.fresh)


def _existing_run(path: str | Path) -> Any:
    from pipeline.artifacts import RunLayout

    p = Path(path)
    if not p.is_dir():
        raise UserError(p, "run directory not found")
    if not (p / "run.json").is_file():
        raise UserError(p, "not a run directory (no run.json; create one with `pipeline build`)")
    return RunLayout(p)


def _print_json_summary(path: Path) -> None:
    import json

    data = json.loads(Path(path).read_text())
    data.pop("_meta", None)
    print(f"wrote {path}")
    for key in ("image", "node"):
        if isinstance(data.get(key), dict):
            m = data[key]
            print(
                f"  {key:5s} level: P={m.get('precision', float('nan')):.4f} R={m.get('recall', float('nan')):.4f} "
                f"F1={m.get('f1', float('nan')):.4f} Acc={m.get('accuracy', float('nan')):.4f}"
            )


# ------------------------------------------------------------------------------------------ parser


def make_parser() -> argparse.ArgumentParser:
    def global_flags(sub: bool) -> argparse.ArgumentParser:
        # Accepted before or after the command; the sub-level copy must not reset the top-level value.
        g = argparse.ArgumentParser(add_help=False)
        kw = {"default": argparse.SUPPRESS} if sub else {}
        g.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors", **kw)
        g.add_argument("-v", "--verbose", action="count", help="more log output", **(kw or {"default": 0}))
        g.add_argument("-q", "--quiet", action="store_true", help="warnings only, no progress bars", **kw)
        g.add_argument("--log-file", help="also append the log to this file", **(kw or {"default": None}))
        return g

    common = global_flags(sub=True)

    cfg = argparse.ArgumentParser(add_help=False)
    cfg.add_argument("--config", metavar="FILE", help="YAML config (workflows/config/*.yaml format)")
    cfg.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override one config field, e.g. --set build.verify.workers=1 (repeatable)",
    )

    p = argparse.ArgumentParser(
        prog="pipeline",
        description="Unordered photos -> verified topological map (RAVEL); localization (BPL); planning (BASS).",
        parents=[global_flags(sub=False)],
    )
    p.add_argument("--version", action="version", version=f"pipeline {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser("simulate", parents=[common, cfg], help="generate a simulated world (dataset directory)")
    s.add_argument("--scene", required=True, help="world name: home-K or commercial-K (K=0..4 are the benchmark)")
    s.add_argument("--out", required=True, metavar="DATASET_DIR", help="output dataset directory")
    s.add_argument("--seed", type=int, help="layout seed (default: the scene's own seed)")
    s.add_argument("--width", type=int, help="image width, px")
    s.add_argument("--height", type=int, help="image height, px")
    s.add_argument("--scale", type=float, help="world size factor (< 1 for small test worlds)")
    s.add_argument("--streams", type=int, help="number of recorded trajectories")
    s.add_argument("--stream-frames", dest="stream_frames", type=int, help="frames per trajectory")
    s.set_defaults(func=cmd_simulate)

    pa = sub.add_parser(
        "paths", parents=[common, cfg], help="write node-path query streams of a world (the paper's protocol)"
    )
    pa.add_argument("world", metavar="DATASET_DIR", help="a simulated world (pipeline simulate)")
    pa.add_argument("--paths", type=int, help="number of paths (default: paths.paths, 5)")
    pa.add_argument("--nodes", type=int, help="nodes per path (default: paths.nodes, 20)")
    pa.add_argument("--seed", type=int, help="route and jitter seed (default: paths.seed, 0)")
    pa.set_defaults(func=cmd_paths)

    pt = sub.add_parser("perturb", parents=[common], help="write the paper's +noise copy of a dataset")
    pt.add_argument("dataset", metavar="DATASET_DIR")
    pt.add_argument("--out", required=True, metavar="DATASET_DIR", help="output dataset directory")
    pt.add_argument("--seed", type=int, default=0, help="noise seed")
    pt.set_defaults(func=cmd_perturb)

    b = sub.add_parser("build", parents=[common, cfg], help="build the topological map of an image folder or dataset")
    b.add_argument("source", metavar="IMAGES_OR_DATASET_DIR", help="a folder of photos, or a dataset directory")
    b.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (created)")
    b.add_argument("--preset", help="named preset, e.g. paper, fast, sift, no-msf; chain with '+' (fast+no-msf)")
    b.add_argument(
        "--force",
        action="store_true",
        help="build into a RUN made with other settings or another source: its run.json is replaced and each stage "
        "recomputes what its settings' hash says is stale (features and verified pairs under unchanged settings are reused)",
    )
    stages = "ingest, features, describe, calibrate, retrieve, verify, prune, bridge (retrieval.bridge_k > 0), export"
    b.add_argument("--only", metavar="STAGE", help=f"run just this stage (its inputs must exist); stages: {stages}")
    b.add_argument("--until", metavar="STAGE", help=f"stop after this stage; stages: {stages}")
    b.add_argument("--scheduler", metavar="ADDRESS", help="dask.distributed scheduler address for verification")
    b.add_argument(
        "--feature-cache", metavar="DIR", help="share local features with other runs: RUN/features links to DIR"
    )
    b.add_argument(
        "--verify-cache",
        metavar="DIR",
        help="share verification results with other runs: RUN/verify_chunks links to DIR",
    )
    b.add_argument(
        "--recalibrate",
        action="store_true",
        help="compute tau, d_VPR and the VLAD vocabulary again instead of keeping the RUN's (drops a pin)",
    )
    b.add_argument(
        "--calibration",
        metavar="FILE",
        help="use this recorded calibration.json (and the vocabulary beside it) for this and later builds of RUN",
    )
    b.set_defaults(func=cmd_build)

    g = sub.add_parser(
        "gc",
        parents=[common],
        help="delete the features and verification results of images no longer in the RUN; reports bytes freed",
    )
    g.add_argument("run", metavar="RUN_DIR")
    g.add_argument("--dry-run", action="store_true", help="only report what would be deleted")
    g.set_defaults(func=cmd_gc)

    r = sub.add_parser("reconstruct", parents=[common, cfg], help="SfM with pycolmap on RUN/colmap/database.db")
    r.add_argument("run", metavar="RUN_DIR")
    r.add_argument(
        "--threads",
        type=int,
        default=1,
        help="COLMAP mapper threads (default 1: repeatable; more or -1 = all cores: faster, not repeatable)",
    )
    r.set_defaults(func=cmd_reconstruct)

    e = sub.add_parser("evaluate", parents=[common, cfg], help="score a map against ground truth")
    e.add_argument("run", metavar="RUN_DIR")
    e.add_argument("--gt", required=True, metavar="DATASET_DIR", help="dataset directory with GT topology")
    e.set_defaults(func=cmd_evaluate)

    pg = sub.add_parser(
        "posegt",
        parents=[common, cfg],
        help="a dataset directory (ground-truth overlaps) from a posed photo collection",
        description="Derive ground-truth image overlaps from camera poses (docs/evaluation.md): each image is "
        "its own node; pairs closer than evaluate.pose_max_distance_m whose optical axes differ by less than "
        "evaluate.pose_max_angle_deg overlap. Then `build OUT` and `evaluate RUN --gt OUT`.",
    )
    pg.add_argument("kind", choices=["kitti", "colmap", "csv"], help="pose source format")
    pg.add_argument("source", help="kitti: folder with poses.txt + frames; colmap: model folder; csv: the CSV file")
    pg.add_argument("--out", required=True, metavar="DATASET_DIR", help="dataset directory to write")
    pg.add_argument("--images", metavar="DIR", help="colmap/csv: folder of the photos")
    pg.add_argument("--min-shared-points", type=int, default=0, help="colmap: also require N shared 3D points")
    pg.set_defaults(func=cmd_posegt)

    lo = sub.add_parser("localize", parents=[common, cfg], help="replay an image stream against a map (BPL)")
    lo.add_argument("run", metavar="RUN_DIR")
    lo.add_argument("--stream", required=True, metavar="STREAM_DIR", help="DATASET/streams/<name>")
    lo.add_argument("--condition", default="clean", help="clean | rotation | rot+gauss | rot+poisson | rot+crop")
    lo.add_argument(
        "--method",
        default="bpl",
        help="bpl (default) or a baseline/ablation name; several comma-separated replay in one process",
    )
    lo.add_argument(
        "--output",
        metavar="FILE",
        help="output Parquet (default RUN/localization/<stream>...); with several methods it must hold {method}",
    )
    lo.set_defaults(func=cmd_localize)

    n = sub.add_parser("navigate", parents=[common, cfg], help="simulated BASS navigation rollouts")
    n.add_argument("run", metavar="RUN_DIR")
    n.add_argument("--world", metavar="DATASET_DIR", help="simulated world the map was built from (rollouts)")
    n.add_argument(
        "--stream", metavar="STREAM_DIR", help="replay BASS on this recorded stream instead (needs --goal-image)"
    )
    n.add_argument("--episodes", type=int, default=10, help="number of episodes")
    n.add_argument(
        "--out", metavar="PATH", help="output folder (rollouts) or Parquet file (replay); default under RUN/navigation"
    )
    n.add_argument("--goal-image", metavar="FILE", help="use this image as every episode's goal")
    n.set_defaults(func=cmd_navigate)

    nr = sub.add_parser(
        "navreport", parents=[common], help="BASS navigation tables and figures from navigate --out folders"
    )
    nr.add_argument("dirs", nargs="+", metavar="NAV_DIR", help="folders .../<world>/<variant>/ of `navigate --out`")
    nr.add_argument("--out", required=True, metavar="DIR", help="report folder")
    nr.add_argument("--world", action="append", metavar="DATASET_DIR", help="world folders for the floor plans")
    nr.add_argument("--no-figures", action="store_true", help="tables only")
    nr.set_defaults(func=cmd_navreport)

    rp = sub.add_parser("report", parents=[common], help="write reports/<name>/ (Markdown + HTML) from runs")
    rp.add_argument("name", help="report name (folder under --out-root)")
    rp.add_argument("runs", nargs="+", metavar="RUN_DIR")
    rp.add_argument("--gt", action="append", metavar="DATASET_DIR", help="ground truth per run (repeat, in order)")
    rp.add_argument(
        "--out-root", help="parent folder of the report (default: reports, or reports/localization with --localization)"
    )
    rp.add_argument("--title", help="report title")
    rp.add_argument(
        "--localization",
        action="store_true",
        help="the localization report (BPL vs baselines, ablation, query conditions) from the runs' replays",
    )
    rp.add_argument("--note", action="append", metavar="TEXT", help="a line for the provenance section (repeatable)")
    rp.add_argument(
        "--summary",
        metavar="FILE",
        help="Markdown file: its paragraphs (blank-line separated) open the report as 'How this was produced'",
    )
    rp.add_argument(
        "--wall-time",
        dest="wall_time",
        type=float,
        metavar="SECONDS",
        help="wall time of the run behind the report (default: the sum of the runs' own wall times)",
    )
    rp.add_argument(
        "--workflow-config",
        metavar="FILE",
        help="the Snakemake config file that produced the runs: its settings open the report (the report rules pass it)",
    )
    rp.add_argument(
        "--started-at",
        type=float,
        metavar="EPOCH_S",
        help="when the workflow behind the report started (Unix time): the report's wall time is from then to now",
    )
    rp.set_defaults(func=cmd_report)

    i = sub.add_parser("inspect", parents=[common], help="list a run's artifacts: rows, versions, hashes, stats")
    i.add_argument("run", metavar="RUN_DIR")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=cmd_inspect)

    tm = sub.add_parser(
        "timings", parents=[common], help="where a Snakemake run's time went, per rule (from .snakemake/metadata)"
    )
    tm.add_argument("workdir", metavar="WORKDIR", help="the folder Snakemake ran in (holds .snakemake/)")
    tm.add_argument("--out", metavar="DIR", help="also write DIR/workflow_jobs.parquet and DIR/timings.md")
    tm.add_argument("--title", default="Workflow timings", help="heading of the Markdown")
    tm.add_argument(
        "--group",
        metavar="REGEX",
        help="also sum job time by the regex's first capture group in each output path, "
        "e.g. 'runs/[^/]+/([^/]+)/' (condition) or 'runs/([^/]+)/' (world)",
    )
    tm.set_defaults(func=cmd_timings)

    d = sub.add_parser("demo", parents=[common], help="generate a small world, map it, evaluate and localize")
    d.add_argument("--out", default="data/demo", help="demo folder (world/ and run/ inside)")
    d.add_argument("--scene", default="home-0", help="world to generate")
    d.add_argument("--preset", default="fast", help="mapping preset")
    d.add_argument("--fresh", action="store_true", help="delete the demo folder first")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    from pipeline import log as plog

    parser = make_parser()
    args = parser.parse_args(argv)
    plog.setup(args.verbose, args.quiet, args.log_file)
    t0 = time.perf_counter()
    try:
        rc = int(args.func(args) or 0)
    except UserError as exc:
        if args.debug:
            raise
        print(f"error: {exc.one_line()}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted (finished work is kept; re-run to resume)", file=sys.stderr)
        return 130
    log.debug("%s finished in %.1f s", args.command, time.perf_counter() - t0)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
