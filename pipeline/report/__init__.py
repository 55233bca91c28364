"""``report``: reports/<name>/README.md + index.html (+ PNG figures and report.json) from runs.

For every run the report reads its evaluation (computing it when a ground-truth dataset is known
and the evaluation is missing or was made against another dataset), calibration and graph
statistics, and writes:

* tables: image- and node-level P/R/F1/Acc per run, structural statistics (with the share of
  wall-crossing edges), calibration (tau, d_VPR, fallback), and the paper's tables with our
  aggregated numbers beside the paper's (:func:`pipeline.report.markdown.paper_tables`);
* figures: each map on its floor plan (true positive / false positive / missed edges), the
  calibration histograms with tau and d_VPR marked, F1 per world and a precision-recall scatter;
* provenance: the command, git commit, machine (CPU count, RAM, CPU model) and wall time.

Method, world, category and noise of a run come from its run.json (``preset``, ``dataset_root``)
and can be overridden with ``meta["runs"][<run dir or name>] = {"method": ..., "world": ...,
"category": ..., "noise": ...}``.
"""

from __future__ import annotations

import logging
import os
import platform
import re
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from pipeline.artifacts import DatasetLayout, RunLayout, git_commit, read_json, write_json
from pipeline.errors import UserError
from pipeline.report.markdown import PAPER, Section, category_of, fmt, method_key, paper_tables

__all__ = [
    "PAPER",
    "collect_run",
    "machine_info",
    "main",
    "opening_sections",
    "paper_tables",
    "portable",
    "provenance_section",
    "world_generator",
]

log = logging.getLogger(__name__)


def machine_info() -> dict[str, Any]:
    """CPU count, RAM (GiB, from /proc/meminfo), CPU model and platform of this machine."""
    info: dict[str, Any] = {"nproc": os.cpu_count(), "platform": platform.platform(), "ram_gib": None, "cpu": None}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                info["ram_gib"] = round(int(line.split()[1]) / (1024 * 1024), 1)
                break
    except OSError:
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return info


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "run"


def _resolve_gt(run: RunLayout, gt: Path | None) -> DatasetLayout | None:
    if gt is not None:
        return DatasetLayout(Path(gt))
    if run.run_json.is_file():
        root = run.dataset_root()
        if root is not None and (root / "gt_edges.parquet").is_file():
            return DatasetLayout(root)
    return None


def _evaluation(run: RunLayout, gt: DatasetLayout | None, explicit: bool) -> dict[str, Any] | None:
    """The run's evaluation.json, brought up to date when its dataset is known.

    Without ``explicit`` (dataset from run.json) an evaluation made against another dataset is kept.
    """
    from pipeline.config import EvaluateConfig, from_dict
    from pipeline.evaluate import main as evaluate_main

    existing = read_json(run.evaluation) if run.evaluation.is_file() else None
    if gt is None or not gt.gt_edges.is_file() or not run.edges.is_file():
        return existing
    recorded = Path(existing.get("dataset", "")) if existing is not None else None
    # another dataset on purpose = one that exists here and is not the run's (a relative path
    # recorded from another working directory does not count)
    other = recorded is not None and recorded.is_dir() and recorded.resolve() != Path(gt.root).resolve()
    if other and not explicit:
        return existing  # evaluated on purpose against another dataset: keep it
    # (re)evaluate with the recorded settings; skipped by evaluate itself when still fresh
    cfg = from_dict(EvaluateConfig, (existing or {}).get("config"), "evaluate")
    return read_json(evaluate_main(cfg, run, gt))


# Config fields that never change a map (where it is exported, how many workers verify it).
_NOT_RESULT = ("export.", "verify.workers", "verify.scheduler", "verify.chunk_size", "features.device")


def config_variant(info: dict[str, Any]) -> dict[str, Any]:
    """Fields of a run's recorded config that differ from its preset's (``--set`` overrides).

    Fields that cannot change the map (``_NOT_RESULT``) are ignored. Empty when the run is its
    preset exactly, or when run.json lacks the preset or config.
    """
    from pipeline.config import preset_overrides

    preset, cfg = info.get("preset"), info.get("config")
    if not preset or not isinstance(cfg, dict):
        return {}
    try:
        return preset_overrides(cfg, preset, _NOT_RESULT)
    except UserError:
        return {}


def _variant_text(variant: dict[str, Any]) -> str:
    """``a.b=1, c.d=x`` for a run's variant (sorted), '' for none."""
    return ", ".join(f"{k}={v}" for k, v in sorted(variant.items()))


def collect_run(run_dir: Path, gt: Path | None = None, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything the report shows about one run, as a JSON-able record."""
    run = RunLayout(Path(run_dir))
    if not run.root.is_dir():
        raise UserError(run.root, "run directory not found")
    info = read_json(run.run_json) if run.run_json.is_file() else {}
    dataset = _resolve_gt(run, gt)
    ev = _evaluation(run, dataset, explicit=gt is not None)
    if ev is not None and ev.get("dataset"):  # figures and labels follow the dataset actually scored
        dataset = DatasetLayout(Path(ev["dataset"]))
    world = (
        dataset.root.name
        if dataset is not None
        else (Path(info["dataset_root"]).name if info.get("dataset_root") else "")
    )
    label = run.root.name
    if run.root.parent.name in ("clean", "noise"):  # the workflow's runs/<scene>/<condition>/<method> layout
        label = "/".join(run.root.parts[-3:])
    elif run.root.parent.parent.name == "real-runs":  # the workflow's real-runs/<collection>/<method>
        label = "/".join(run.root.parts[-2:])
    rec: dict[str, Any] = {
        "run": label,
        "path": str(run.root),
        "method": info.get("preset", "unknown"),
        "world": world or "unknown",
        "gt": str(dataset.root) if dataset is not None else None,
        "wall_time_s": info.get("wall_time_s"),
        "stages": {k: v.get("wall_time_s") for k, v in (info.get("stages") or {}).items()},
    }
    if dataset is not None:
        rec.update(world_generator(dataset.root))
    o = dict(overrides or {})
    rec.update({k: o[k] for k in ("method", "world", "category", "noise") if k in o})
    rec.setdefault("category", category_of(rec["world"]))
    rec.setdefault("noise", any("noise" in str(v).lower() for v in (rec["world"], rec["run"], rec.get("gt") or "")))
    rec["method_key"] = method_key(rec["method"])
    rec["variant"] = config_variant(info)
    if rec["variant"]:  # a --set variant of a preset is not that preset's row in the paper tables
        rec["method_key"] += f" [{_variant_text(rec['variant'])}]"
    if ev is not None:
        rec["metrics"] = {k: ev["image"][k] for k in ("precision", "recall", "f1", "accuracy")}
        rec["image"] = ev["image"]
        rec["node"] = ev["node"]
        rec["structure"] = ev.get("structure", {})
        rec["wall_crossing"] = ev.get("wall_crossing", {})
        rec["true_edge"] = (ev.get("config") or {}).get("true_edge", "same-or-adjacent")
    else:
        rec["metrics"] = None
    if run.graph_stats.is_file():
        gs = read_json(run.graph_stats)
        gs.pop("_meta", None)
        rec["graph_stats"] = gs
    if run.verified.is_file() or run.calibration_samples.is_file():
        from pipeline.evaluate.correlation import pearson_descriptor_inliers

        corr = pearson_descriptor_inliers(run)
        rec["pearson_r"] = {k: corr.get(k) for k in ("r", "pairs", "encoder", "extractor")}
    if run.calibration.is_file():
        cal = read_json(run.calibration)
        rec["calibration"] = {k: cal.get(k) for k in ("tau", "d_vpr", "fallback_used", "anchors", "distance_metric")}
    return rec


def world_generator(dataset_root: Path) -> dict[str, Any]:
    """``{"generator", "surface_detail"}`` of a simulated dataset (from world.json); ``{}`` for real ones."""
    world_json = DatasetLayout(Path(dataset_root)).world_json
    if not world_json.is_file():
        return {}
    from pipeline.sim.render import surface_detail_of

    wj = read_json(world_json)
    return {"generator": wj.get("generator"), "surface_detail": surface_detail_of(wj)}


def _flat_settings(value: Any, prefix: str = "") -> list[str]:
    """``a.b: value`` lines of a nested settings mapping (lists and scalars as YAML-like text)."""
    if isinstance(value, dict):
        return [line for k, v in value.items() for line in _flat_settings(v, f"{prefix}{k}.")]
    text = "[" + ", ".join(str(v) for v in value) + "]" if isinstance(value, list) else str(value)
    return [f"`{prefix.rstrip('.')}`: {text}"]


def opening_sections(meta: dict[str, Any]) -> list[Section]:
    """'How this was produced' from the workflow's config file (``meta["workflow_config"]``: what
    any regeneration can state), then the hand-written notes of ``meta["summary"]``, if given."""
    out: list[Section] = []
    wc = meta.get("workflow_config")
    if wc:
        text = [
            f"Workflow: `snakemake --configfile {wc['path']} ...` (the `make` target of the same name runs it); "
            "the report rule ran after every job it depends on. The config's settings:",
            "; ".join(_flat_settings(wc.get("settings") or {})),
        ]
        out.append(Section("How this was produced", text))
    paras = meta.get("summary") or []
    if paras:
        title = "Notes on the run (hand-written)" if wc else "How this was produced"
        out.append(Section(title, [str(p) for p in paras]))
    return out


def portable(value: Any, root: Path | None = None) -> Any:
    """``value`` with every absolute path string under ``root`` (default: the working directory, the
    repository when a make target runs) made relative to it, so a report records no machine paths."""
    base = Path(root or Path.cwd()).resolve()
    if isinstance(value, dict):
        return {k: portable(v, base) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [portable(v, base) for v in value]
    if isinstance(value, str) and value.startswith("/"):
        try:
            return str(Path(value).relative_to(base))
        except ValueError:
            return value
    return value


def provenance_section(meta: dict[str, Any], records: list[dict[str, Any]], machine: dict[str, Any]) -> Section:
    command = meta.get("command") or " ".join(["python", *sys.argv])
    wall = meta.get("wall_time_s")
    source = meta.get("wall_time_source", "given")
    if wall is None:
        times = [r["wall_time_s"] for r in records if r.get("wall_time_s") is not None]
        wall = sum(times) if times else None
        source = (
            f"sum over {len(times)} run(s) of their stages' computation times in run.json; work shared between "
            "runs (feature caches, simulation, evaluation) is not in it: pass --wall-time for a workflow's figure"
            if times
            else "unknown"
        )
    text = [
        f"Command: `{command}`",
        f"Git commit: `{meta.get('git_commit') or 'unknown'}`",  # read by main() before it wrote anything
        f"Machine: {machine['nproc']} CPU(s), {fmt(machine['ram_gib'], 1)} GiB RAM, {machine['cpu'] or 'unknown CPU'}, "
        f"{machine['platform']}",
        f"Wall time: {fmt(wall, 1)} s ({source})",
        f"Generated: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}",
    ]
    worlds = Counter(  # one count per simulated dataset (docs/worlds.md: sim-2 adds the surface wear)
        {
            r.get("gt"): f"{r['generator']} (surface_detail {r.get('surface_detail', 0.0)})"
            for r in records
            if r.get("generator")
        }.values()
    )
    if worlds:
        text.append("Simulated worlds: " + ", ".join(f"generator {k}: {v} world(s)" for k, v in sorted(worlds.items())))
    if meta.get("notes"):
        text.append(str(meta["notes"]))
    return Section("Provenance", text)


def _method_label(r: dict[str, Any]) -> str:
    variant = r.get("variant") or {}
    return r["method"] + (f" [{_variant_text(variant)}]" if variant else "")


def _level_table(records: list[dict[str, Any]], level: str) -> Section:
    rows = []
    for r in records:
        m = r.get(level)
        if not m:
            rows.append([r["run"], _method_label(r), r["world"], "—", "—", "—", "—", "—", "—", "—", "—"])
            continue
        count = m.get("images" if level == "image" else "nodes")
        rows.append(
            [r["run"], _method_label(r), r["world"], fmt(count), fmt(m["tp"]), fmt(m["fp"]), fmt(m["fn"])]
            + [fmt(m[k]) for k in ("precision", "recall", "f1", "accuracy")]
        )
    unit = "images" if level == "image" else "nodes"
    text = (
        [
            "An image pair is true when its nodes are equal or adjacent in the ground truth; negatives are all other pairs."
        ]
        if level == "image"
        else ["Predicted image edges mapped to node pairs (same-node edges dropped); true pairs are the GT edges."]
    )
    return Section(
        f"Mapping, {level} level",
        text,
        ["Run", "Method", "World", unit, "TP", "FP", "FN", "P", "R", "F1", "Acc"],
        rows,
    )


def _structure_table(records: list[dict[str, Any]]) -> Section:
    rows = []
    for r in records:
        s = (r.get("structure") or {}).get("image_graph") or r.get("graph_stats") or {}
        g = (r.get("structure") or {}).get("gt_node_graph") or {}
        w = r.get("wall_crossing") or {}
        share = fmt(w.get("share")) if w.get("available") else "—"
        rows.append(
            [
                r["run"],
                fmt(s.get("edges")),
                fmt(s.get("components")),
                fmt(s.get("largest_component_share")),
                fmt(s.get("mean_degree"), 2),
                fmt(s.get("diameter")),
                fmt(s.get("avg_shortest_path"), 2),
                fmt(g.get("diameter")),
                share,
            ]
        )
    return Section(
        "Graph structure",
        [
            "Hop counts on the largest component of the predicted image graph (sampled above 2000 vertices); "
            "GT diameter is that of the ground-truth node graph. Wall-crossing: share of predicted edges whose "
            "straight segment between the camera positions crosses a blocked cell of the floor plan."
        ],
        [
            "Run",
            "Edges",
            "Components",
            "Largest share",
            "Mean degree",
            "Diameter",
            "Avg path",
            "GT diameter",
            "Wall-crossing",
        ],
        rows,
    )


def _method_means_table(records: list[dict[str, Any]]) -> Section | None:
    """Every method key (paper rows and our variants) as means over its simulated-world runs: node
    P/R/F1, image F1, and how whole the map is (components, largest component share of the images)."""
    groups: dict[tuple[str, bool], list[dict[str, Any]]] = {}
    for r in records:
        if r.get("node") and r.get("category") in ("home", "commercial"):
            groups.setdefault((r["method_key"], bool(r.get("noise"))), []).append(r)
    if not groups:
        return None

    def values(r: dict[str, Any]) -> list[Any]:  # one record's cells, in the order of ``columns``
        node, graph = r["node"], (r.get("structure") or {}).get("image_graph") or {}
        return [
            node.get("precision"),
            node.get("recall"),
            node.get("f1"),
            (r.get("image") or {}).get("f1"),
            graph.get("components"),
            graph.get("largest_component_share"),
        ]

    columns = ("node P", "node R", "node F1", "image F1", "components", "largest share")
    rows = []
    for (method, noise), rs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        table = [values(r) for r in rs]
        cells = []
        for k, column in enumerate(columns):
            vals = [float(row[k]) for row in table if row[k] is not None]
            cells.append(fmt(sum(vals) / len(vals) if vals else None, 1 if column == "components" else 3))
        rows.append([method, "+noise" if noise else "clean", str(len(rs)), *cells])
    return Section(
        "Methods at a glance",
        [
            "Means over the simulated-world runs of each method (paper rows and our variants alike; a variant is "
            "the preset chain's last part, e.g. ravel-factor, ravel-cnn-gem, ravel-nz = tau from the non-zero "
            "anchor pairs). Components and largest share are those of the predicted image graph: node-level F1 "
            "does not see a map that falls apart, and a map is for navigating."
        ],
        ["Method", "Condition", "Runs", *columns],
        rows,
    )


def _false_edge_table(records: list[dict[str, Any]]) -> Section | None:
    """Where the false node edges land: GT hops between their nodes, per method (simulated worlds)."""
    from pipeline.evaluate.metrics import FALSE_EDGE_HOP_BINS

    groups: dict[tuple[str, bool], list[dict[str, int]]] = {}
    for r in records:
        hops = (r.get("node") or {}).get("false_edges_by_gt_hops")
        if hops and r.get("category") in ("home", "commercial"):
            groups.setdefault((r["method_key"], bool(r.get("noise"))), []).append(hops)
    if not groups:
        return None
    rows = []
    for (method, noise), hs in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        total = sum(sum(h.values()) for h in hs)
        shares = [sum(h[b] for h in hs) / total if total else None for b in FALSE_EDGE_HOP_BINS]
        rows.append(
            [
                method,
                "+noise" if noise else "clean",
                str(len(hs)),
                fmt(total / len(hs), 1),
                *[fmt(x, 3) for x in shares],
            ]
        )
    return Section(
        "False node edges by ground-truth distance",
        [
            "For each false positive node edge, the hop distance in the GT graph between its two nodes; shares pooled "
            "over the runs of a method (simulated worlds only). 2 hops: a near miss (the nodes share a GT neighbour, "
            "about 1 m apart at the 0.5 m node spacing: views that really overlap); 6+: farther, or not connected "
            "(perceptual aliasing, or one long sight line such as a corridor)."
        ],
        ["Method", "Condition", "Runs", "false edges / run", *[f"{b} hops" for b in FALSE_EDGE_HOP_BINS]],
        rows,
    )


def _calibration_table(records: list[dict[str, Any]]) -> Section:
    rows = []
    for r in records:
        c = r.get("calibration") or {}
        pr = r.get("pearson_r") or {}
        rows.append(
            [
                r["run"],
                fmt(c.get("tau"), 1),
                fmt(c.get("d_vpr"), 3),
                fmt(c.get("fallback_used")),
                fmt(pr.get("r"), 3),
                fmt(pr.get("pairs")),
            ]
        )
    p = PAPER["calibration"]
    return Section(
        "Calibration",
        [
            f"Paper (GRScenes, MegaLoc + LightGlue): mean tau {p['tau_mean']}, mean d_VPR {p['d_vpr_mean']}; "
            "fallback values tau = 15, d_VPR = 1.7. Pearson r: descriptor similarity (1 - d^2/2) vs verified "
            "inliers over the verified pairs and the calibration samples."
        ],
        ["Run", "tau (inliers)", "d_VPR (L2)", "Fallback", "Pearson r", "Pairs"],
        rows,
    )


def _sensitivity_table(records: list[dict[str, Any]]) -> Section | None:
    """Hyperparameter sensitivity: each preset beside its ``--set`` variants, means over worlds."""
    import numpy as np

    bases = {method_key(r["method"]) for r in records if r.get("variant")}
    if not bases:
        return None
    groups: dict[tuple[str, bool, str], list[dict[str, Any]]] = {}
    for r in records:
        base = method_key(r["method"])
        if base in bases and r.get("node"):
            groups.setdefault((base, bool(r.get("noise")), _variant_text(r.get("variant") or {})), []).append(r)

    def mean(rs: list[dict[str, Any]], get: Any) -> float | None:
        vals = [get(r) for r in rs]
        vals = [float(v) for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    rows = []
    for (base, noise, variant), rs in sorted(groups.items()):  # the preset itself ('' variant) first
        rows.append(
            [
                base,
                variant or "(preset as is)",
                "+noise" if noise else "clean",
                str(len({r["world"] for r in rs})),
                fmt(mean(rs, lambda r: r["node"]["precision"]), 3),
                fmt(mean(rs, lambda r: r["node"]["recall"]), 3),
                fmt(mean(rs, lambda r: r["node"]["f1"]), 3),
                fmt(mean(rs, lambda r: r["image"]["f1"]), 3),
                fmt(mean(rs, lambda r: (r.get("calibration") or {}).get("tau")), 1),
                fmt(mean(rs, lambda r: (r.get("graph_stats") or {}).get("loop_edges")), 1),
                fmt(mean(rs, lambda r: (r.get("graph_stats") or {}).get("edges")), 1),
            ]
        )
    return Section(
        "Hyperparameter sensitivity",
        [
            "Each preset beside the runs that change one or more of its fields (`--set`, or a workflow method "
            "given as {preset, set}); means over the worlds. Node-level P/R/F1 unless marked image."
        ],
        [
            "Method",
            "Variant",
            "Images",
            "Worlds",
            "node P",
            "node R",
            "node F1",
            "image F1",
            "tau",
            "loop edges",
            "edges",
        ],
        rows,
    )


def _real_table(records: list[dict[str, Any]]) -> Section | None:
    """Runs on real collections (category other), with the ground-truth rule their dataset records."""
    rows = []
    for r in records:
        if r.get("category") != "other" or not r.get("image"):
            continue
        rule = "—"
        if r.get("gt"):
            pg = Path(r["gt"]) / "posegt.json"
            if pg.is_file():
                c = read_json(pg).get("config") or {}
                rule = (
                    f"poses: < {fmt(c.get('pose_max_distance_m'), 1)} m and < {fmt(c.get('pose_max_angle_deg'), 0)} deg"
                )
        m = r["image"]
        rows.append(
            [r["run"], _method_label(r), r["world"], rule, fmt(m.get("images"))]
            + [fmt(m[k]) for k in ("precision", "recall", "f1", "accuracy")]
        )
    if not rows:
        return None
    return Section(
        "Real collections with pose ground truth",
        [
            "Each image is its own node; a pair is true when the rule holds (docs/evaluation.md, `pipeline posegt`). "
            "Image level = node level here. Kept out of the simulated worlds' means."
        ],
        ["Run", "Method", "Collection", "Ground truth", "images", "P", "R", "F1", "Acc"],
        rows,
    )


def _pearson_table(records: list[dict[str, Any]]) -> Section:
    """Pearson r per global-descriptor encoder: mean ± std over the runs that use it (+noise apart)."""
    import numpy as np

    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        pr = r.get("pearson_r") or {}
        if pr.get("r") is None:
            continue
        cond = "+noise" if r.get("noise") else "clean"
        enc = str(pr.get("encoder") or "unknown")
        if enc == "vlad" and pr.get("extractor"):
            enc = f"vlad on {pr['extractor']}"
        groups.setdefault((enc, cond), []).append(pr)
    rows = []
    for (enc, cond), prs in sorted(groups.items()):
        rs = np.array([p["r"] for p in prs], dtype=float)
        rows.append(
            [
                enc,
                cond,
                str(len(prs)),
                fmt(float(rs.mean()), 3),
                fmt(float(rs.std()), 3),
                fmt(sum(p["pairs"] for p in prs)),
            ]
        )
    return Section(
        "Descriptor-inlier correlation per encoder",
        [
            "Pearson r between global-descriptor similarity (1 - d^2/2) and verified inliers, mean and std over "
            "the runs of each encoder. The paper reports r only as plots (strong for the VPR-trained MegaLoc, "
            "weak for ImageNet ResNet and DINOv2); no VPR-trained weights are available offline here."
        ],
        ["Encoder", "Mapping images", "Runs", "mean r", "std r", "Pairs"],
        rows,
    )


def main(
    name: str,
    runs: list[Path],
    out_root: Path = Path("reports"),
    title: str = "",
    gt: list[Path] | None = None,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write reports/<name>/README.md and index.html (+ figures, report.json); return the folder.

    gt: one dataset per run, or one for all runs, or None (each run's dataset_root from run.json).
    """
    from pipeline.report import figures
    from pipeline.report import html as html_render
    from pipeline.report import markdown as md_render

    if not runs:
        raise UserError(None, "report needs at least one run directory")
    if not name or "/" in name or name in (".", ".."):
        raise UserError(None, f"report name '{name}' must be a plain folder name")
    meta = dict(meta or {})
    # the tree as it was before this report rewrote its own (tracked) files, not after
    meta.setdefault("git_commit", git_commit())
    gts: list[Path | None]
    if gt is None:
        gts = [None] * len(runs)
    elif len(gt) == 1:
        gts = [Path(gt[0])] * len(runs)
    elif len(gt) == len(runs):
        gts = [Path(g) for g in gt]
    else:
        raise UserError("--gt", f"give one dataset for all runs or one per run ({len(runs)}), got {len(gt)}")
    for g in gts:
        if g is not None and not (g / "images.parquet").is_file():
            raise UserError(g / "images.parquet", "ground-truth dataset has no images.parquet")
    out = Path(out_root) / name
    out.mkdir(parents=True, exist_ok=True)
    overrides = meta.get("runs") or {}
    records = []
    seen: dict[str, int] = {}
    for run_dir, g in zip(runs, gts):
        o = overrides.get(str(run_dir)) or overrides.get(Path(run_dir).name) or {}
        rec = collect_run(Path(run_dir), g, o)
        base = rec["run"]
        if base in seen:  # two runs with the same folder name: make labels unique
            seen[base] += 1
            rec["run"] = f"{base}-{seen[base]}"
        else:
            seen[base] = 0
        records.append(rec)

    sections = [*opening_sections(meta), provenance_section(meta, records, machine_info())]
    means = _method_means_table(records)
    if means is not None:
        sections.append(means)
    sections += [_level_table(records, "image"), _level_table(records, "node"), _structure_table(records)]
    false_edges = _false_edge_table(records)
    if false_edges is not None:
        sections.append(false_edges)
    sections.append(_calibration_table(records))
    sections.append(_pearson_table(records))
    real = _real_table(records)
    if real is not None:
        sections.append(real)
    sens = _sensitivity_table(records)
    if sens is not None:
        sections.append(sens)
    summary_figs: list[tuple[str, str]] = []
    if figures.pr_scatter(records, out / "pr_scatter.png"):
        summary_figs.append(("pr_scatter.png", "Precision vs recall (node level), one point per run"))
    if figures.per_world_bars(records, out / "per_world_f1.png"):
        summary_figs.append(("per_world_f1.png", "Node-level F1 per method: one dot per world, the mean marked"))
    if summary_figs:
        sections.append(Section("Summary figures", figures=summary_figs))
    for level in ("node", "image"):
        sections.append(
            Section(
                f"Comparison with the paper ({level} level)",
                [
                    f"{level.capitalize()}-level metrics, aggregated as in the paper (docs/evaluation.md defines "
                    "both levels; the paper does not say which it used)."
                ],
            )
        )
        sections += paper_tables(records, level)
    per_run: list[tuple[str, str]] = []
    for rec, run_dir in zip(records, runs):
        run = RunLayout(Path(run_dir))
        slug = _slug(rec["run"])
        if rec.get("gt"):
            try:
                png = figures.floorplan_graph(
                    run,
                    DatasetLayout(Path(rec["gt"])),
                    out / f"graph_{slug}.png",
                    title=rec["run"],
                    true_edge=rec.get("true_edge", "same-or-adjacent"),
                )
            except UserError as exc:
                log.warning("no floor-plan figure for %s: %s", rec["run"], exc)
                png = None
            if png:
                per_run.append(
                    (png.name, f"{rec['run']}: true positive (green), false positive (red), missed (orange)")
                )
        png = figures.calibration_histograms(run, out / f"calibration_{slug}.png", title=rec["run"])
        if png:
            per_run.append((png.name, f"{rec['run']}: calibration samples with tau and d_VPR"))
    if per_run:
        sections.append(Section("Per-run figures", figures=per_run))

    title = title or f"Report {name}"
    (out / "README.md").write_text(md_render.render(title, sections))
    (out / "index.html").write_text(html_render.render(title, sections))
    write_json(out / "report.json", portable({"title": title, "runs": records, "meta": meta}))
    log.info("report written to %s", out)
    return out
