"""``report --localization``: the localization tables of the paper from replayed runs.

Input: run directories whose ``localization/`` folder holds the per-stream replays written by
``pipeline localize`` (``<stream>__<condition>__<method>.parquet`` from the workflow, or
``<stream>[-<condition>][-<method>].parquet`` from the command line) and their JSON summaries.
Output: ``<out_root>/<name>/README.md`` + ``index.html`` + ``report.json`` + a belief-over-time
figure.

Aggregation: a (world, query condition, method) cell is the mean over that world's streams; the
tables show mean ± standard deviation over worlds (the paper's localization tables report mean ±
std over datasets). The *Average* row of the conditions table pools the four perturbation
conditions over all worlds, as the paper's does over its four datasets.

Streams of three protocols are kept apart: *node paths* (``pathNN``, ``pipeline paths``: one query
at each node a random path visits, rendered afresh, the paper's protocol; reported first), their
*map views* (``viewNN``: the same routes with the map's own photo of each node as the query, the
protocol of the paper's perturbation table) and *continuous streams*
(everything else: the simulator's trajectories between nodes, or real recordings). Each protocol
gets its own tables and targets.

Method names follow ``pipeline.replay.baselines``; the paper's rows are matched as: single-frame
VPR = MegaLoc, sequence matching (``seq``) = JIST, the PlaceNav-style temporal filter = ViNT.
"""

from __future__ import annotations

import logging
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import DatasetLayout, RunLayout, git_commit, read_json, write_json
from pipeline.config import LocalizeConfig
from pipeline.errors import UserError
from pipeline.replay.baselines import split_hops, split_pyramid
from pipeline.report.markdown import Section, fmt, fmt_pm

__all__ = ["PAPER_LOCALIZATION", "aggregate", "collect", "main", "tables"]

log = logging.getLogger(__name__)

# Typed in from reference/ulvn-paper.tex (accuracy as a fraction).
PAPER_LOCALIZATION: dict[str, Any] = {
    # Table "global localization": (name in the paper, accuracy all frames, accuracy difficult path)
    "main": {
        "bpl": ("BPL (Ours)", 0.9549, 0.9399),
        "vpr": ("MegaLoc", 0.9109, 0.8903),
        "placenav": ("ViNT", 0.8658, 0.7050),
        "seq": ("JIST", 0.8494, 0.8225),
    },
    # Table "Ablation Study for BPL": hops k with adaptive fusion, and k = 1 without it.
    "ablation": {
        "bpl-k1": ("k = 1", 0.9549),
        "bpl-k2": ("k = 2", 0.9447),
        "bpl": ("k = 3", 0.9365),
        "bpl-k3": ("k = 3", 0.9365),
        "bpl-k4": ("k = 4", 0.9242),
        "bpl-k5": ("k = 5", 0.9273),
        "bpl-fixed": ("k = 1, no adaptive fusion", 0.9057),
    },
    # Table "localization under different conditions": (mean, std) over the paper's four datasets.
    "conditions": {
        "rotation": {"vpr": (0.913, 0.104), "seq": (0.722, 0.066), "placenav": (0.895, 0.044), "bpl": (0.966, 0.020)},
        "rot+gauss": {"vpr": (0.743, 0.088), "seq": (0.452, 0.177), "placenav": (0.885, 0.045), "bpl": (0.914, 0.038)},
        "rot+poisson": {
            "vpr": (0.717, 0.114),
            "seq": (0.445, 0.176),
            "placenav": (0.888, 0.037),
            "bpl": (0.896, 0.036),
        },
        "rot+crop": {"vpr": (0.855, 0.151), "seq": (0.525, 0.076), "placenav": (0.640, 0.096), "bpl": (0.945, 0.027)},
        "average": {"vpr": (0.807, 0.133), "seq": (0.536, 0.167), "placenav": (0.827, 0.124), "bpl": (0.930, 0.040)},
    },
}
BASELINES = ("vpr", "seq", "placenav")
PERTURBED = ("rotation", "rot+gauss", "rot+poisson", "rot+crop")
ABLATION_ORDER = (
    "bpl-k0",
    "bpl-k1",
    "bpl-k2",
    "bpl",
    "bpl-k3",
    "bpl-k4",
    "bpl-k5",
    "bpl-fixed",
    "bpl-entropy",
    "bpl-lambda-fixed",
    "bpl-lambda-adaptive",
    "bpl-main",
    "bpl-nojump",
    "bpl-jump-lik",
    "bpl-verify",
    "bpl-verify-guided",
)
METHOD_NOTES = {
    "bpl": "BPL, defaults: K = 3, fixed lambda = 10 (squared L2), piecewise entropy fusion, uniform jump share",
    "bpl-k0": "K = 0 (no diffusion)",
    "bpl-fixed": "K = 3, fixed fusion weight (no adaptive fusion)",
    "bpl-entropy": "main-text fusion w_p = 1 - H",
    "bpl-lambda-fixed": "fixed lambda",
    "bpl-lambda-adaptive": "appendix adaptive lambda",
    "bpl-main": "main-text filter: squared L2, lambda = 5, w_p = 1 - H",
    "bpl-nojump": "no jump share (jump = 0): the paper's filter as written",
    "bpl-jump-lik": "the jump share spread by the frame's likelihood (sensor resetting) instead of uniformly",
    "bpl-verify": "the verified likelihood: the frame's 10 nearest vertices re-scored by local-feature verification at 3 query scales",
    "bpl-verify-guided": "the verified likelihood, also verifying the 5 vertices the filter's prediction ranks highest that the 10 nearest miss",
    "vpr": "single-frame VPR (MegaLoc row)",
    "vpr-verify": "single-frame VPR re-ranked by the same verification",
    "seq": "sequence matching over a window (JIST row)",
    "seq-avg": "window-averaged descriptor",
    "placenav": "PlaceNav-style 1-D temporal filter (ViNT row)",
}
_WORKFLOW_NAME = re.compile(r"^(?P<stream>[^_]+)__(?P<condition>[a-z+]+)__(?P<method>[a-z0-9-]+)$")


PROTOCOLS = {  # protocol -> heading prefix, in report order
    "node-path": "Node paths",
    "map-view": "Map views",
    "continuous": "Continuous streams",
}
_PATH_STREAM = re.compile(r"^path[0-9]+$")
_VIEW_STREAM = re.compile(r"^view([0-9]+)?$")


def protocol_of(stream: str) -> str:
    """``node-path`` for the node-path streams (``path00`` ..), ``map-view`` for their map-view
    twins (``view00`` .., the map's own photos as queries; ``view`` of the real-data adapters),
    ``continuous`` for any other."""
    if _PATH_STREAM.match(stream):
        return "node-path"
    return "map-view" if _VIEW_STREAM.match(stream) else "continuous"


def _note(method: str) -> str:
    if method in METHOD_NOTES:
        return METHOD_NOTES[method]
    hops = split_hops(method)
    if hops is None:
        return method
    base, k = hops
    return f"K = {k}" if base == "bpl" else f"{_note(base)}; K = {k}"


def _jump_note(records: list[dict[str, Any]]) -> str:
    """Which jump share (localize.jump, localize.jump_spread) the default BPL rows ran with."""
    jumps = sorted(
        {(float(r.get("jump", 0.0)), r.get("jump_spread", "uniform")) for r in records if r["method"] == "bpl"}
    )
    if not jumps:
        return ""
    if all(j == 0.0 for j, _ in jumps):
        return "BPL ran without the jump share (jump = 0, the paper's filter)."
    said = " and ".join(
        f"jump = {j:g} spread {'by the likelihood' if k == 'likelihood' else k}" for j, k in jumps if j > 0
    )
    return f"BPL ran with the jump share {said} (docs/localization.md; 0 = the paper's filter, bpl-nojump)."


def _dataset_of(run: RunLayout) -> Path | None:
    """The dataset the run was built from (None when run.json does not lead to one)."""
    try:
        return run.dataset_root()
    except UserError:
        return None


def collect(runs: list[Path]) -> list[dict[str, Any]]:
    """One record per replay summary (``RUN/localization/*.json``) of the given runs."""
    records: list[dict[str, Any]] = []
    for run_dir in runs:
        run = RunLayout(Path(run_dir))
        if not run.localization_dir.is_dir():
            raise UserError(run.localization_dir, "no localization replays in this run (run `pipeline localize` first)")
        root = _dataset_of(run)
        world = root.name if root is not None else run.root.name
        oracle: dict[str, float | None] = {}
        support: dict[str, float | None] = {}
        graph: tuple | None = None  # the run's map (adjacency, vertex_node), read on first use
        found = 0
        for path in sorted(run.localization_dir.glob("*.json")):
            s = read_json(path)
            if "method" not in s or "frames" not in s:
                continue  # not a replay summary
            found += 1
            stream = s.get("stream") or path.stem
            cfg = s.get("config") or {}  # the replay's LocalizeConfig (older replays lack newer fields)
            if root is not None and stream not in oracle:
                oracle[stream] = pose_oracle(root, str(stream))
                graph = graph or map_graph(run)
                support[stream] = map_route_support(*graph, root, str(stream))
            records.append(
                {
                    "run": str(run.root),
                    "dataset": str(root) if root is not None else None,
                    "world": world,
                    "stream": stream,
                    "protocol": protocol_of(str(stream)),
                    "pose_oracle": oracle.get(stream),
                    "route_support": support.get(stream),
                    "condition": s.get("condition", "clean"),
                    "method": s["method"],
                    "frames": int(s["frames"]),
                    "vertices": int(s.get("vertices", 0)),
                    "accuracy": s.get("accuracy"),
                    "within_1_hop": s.get("accuracy_within_1_hop"),
                    "accuracy_difficult": s.get("accuracy_difficult"),
                    "difficult_frames": s.get("difficult_frames"),
                    "mean_update_ms": s.get("mean_update_ms"),
                    "jump": float(cfg.get("jump", 0.0)),  # replays before the field: none
                    # replays before jump_spread existed spread the share uniformly
                    "jump_spread": str(cfg.get("jump_spread", "uniform")),
                    # the verified likelihood's candidate count and weight (None: the replay does not say)
                    "verify_top": cfg.get("verify_top"),
                    "verify_weight": cfg.get("verify_weight"),
                    "verify_guided": cfg.get("verify_guided"),
                    "wall_s": s.get("wall_s"),
                    "table": str(path.with_suffix(".parquet")),
                }
            )
        if not found:
            raise UserError(run.localization_dir, "no localization summaries (*.json) found")
    return records


ORACLE_MAX_YAW_DEG = 45.0  # the pose oracle picks among map images facing within this of the frame


def pose_oracle(dataset_root: Path, stream: str) -> float | None:
    """Accuracy of a localizer that knows every pose: for each frame, the map image nearest in
    position among those facing within ORACLE_MAX_YAW_DEG of the frame (all images when none
    does), scored like the replays (its node = the frame's node). A ceiling of image retrieval
    under the node metric; None when the dataset or stream lacks poses."""
    import pyarrow.parquet as pq

    from pipeline.sim.worlds import wrap_angle

    layout = DatasetLayout(Path(dataset_root))
    images, frames = layout.images, layout.stream(stream) / "frames.parquet"
    if not images.is_file() or not frames.is_file():
        return None
    need = {"node_id", "x_m", "y_m", "yaw_rad"}
    im, fr = pq.read_table(images), pq.read_table(frames)
    if not need <= set(im.column_names) or not need <= set(fr.column_names):
        return None
    ix, iy, iyaw = (im.column(c).to_numpy() for c in ("x_m", "y_m", "yaw_rad"))
    inode = im.column("node_id").to_numpy()
    hits = 0
    for x, y, yaw, node in zip(*(fr.column(c).to_numpy() for c in ("x_m", "y_m", "yaw_rad", "node_id")), strict=True):
        d = np.hypot(ix - x, iy - y)
        facing = np.abs(wrap_angle(iyaw - yaw)) <= np.radians(ORACLE_MAX_YAW_DEG)
        if facing.any():
            d = np.where(facing, d, np.inf)
        hits += int(inode[int(np.argmin(d))] == node)
    return hits / max(fr.num_rows, 1)


ROUTE_SUPPORT_HOPS = LocalizeConfig().hops  # K of the default BPL transition


def map_graph(run: RunLayout) -> tuple[Any, np.ndarray]:
    """The run's map as (sparse vertex adjacency, GT node of each vertex, -1 unknown)."""
    from pipeline.replay.mapdata import load_map
    from pipeline.replay.transition import adjacency_matrix

    md = load_map(run)
    return adjacency_matrix(md.n, md.edge_i, md.edge_j), md.vertex_node


def map_route_support(adjacency: Any, vertex_node: np.ndarray, dataset_root: Path, stream: str) -> float | None:
    """Share of the stream's route steps that the map (:func:`map_graph`) carries within K hops
    (:func:`pipeline.replay.metrics.route_support`, K = the default BPL's); None without node
    ground truth or steps."""
    import pyarrow.parquet as pq

    from pipeline.replay.metrics import route_support

    frames = DatasetLayout(Path(dataset_root)).stream(stream) / "frames.parquet"
    if not frames.is_file() or "node_id" not in pq.read_schema(frames).names:
        return None
    if (vertex_node < 0).all():
        return None
    steps, reached = route_support(
        adjacency, vertex_node, pq.read_table(frames).column("node_id").to_pylist(), ROUTE_SUPPORT_HOPS
    )
    return reached / steps if steps else None


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    vals = [float(v) for v in values if v is not None]
    if not vals:
        return None, None
    return float(np.mean(vals)), float(np.std(vals))


def aggregate(records: list[dict[str, Any]], key: str = "accuracy") -> dict[tuple[str, str], dict[str, Any]]:
    """(condition, method) -> mean/std over worlds of the per-world mean over streams, + per world."""
    per_world: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    for r in records:
        if r.get(key) is not None:
            per_world[(r["condition"], r["method"], r["world"])].append(float(r[key]))
    cells: dict[tuple[str, str], dict[str, Any]] = {}
    for (cond, method, world), vals in sorted(per_world.items()):
        cell = cells.setdefault((cond, method), {"worlds": {}})
        cell["worlds"][world] = float(np.mean(vals))
    for cell in cells.values():
        cell["mean"], cell["std"] = _mean_std(list(cell["worlds"].values()))
        cell["n_worlds"] = len(cell["worlds"])
    return cells


def _pooled(cells: dict, method: str) -> list[float]:
    """Per-world accuracies of ``method`` under all four perturbations, pooled (the paper's average row)."""
    return [v for c in PERTURBED for v in (cells.get((c, method)) or {"worlds": {}})["worlds"].values()]


def _cell(cells: dict, cond: str, method: str, digits: int = 3) -> str:
    c = cells.get((cond, method))
    return fmt_pm(c["mean"], c["std"], digits) if c else "—"


def _mean(cells: dict, cond: str, method: str) -> float | None:
    c = cells.get((cond, method))
    return None if c is None else c["mean"]


def tables(records: list[dict[str, Any]], protocol: str | None = None) -> list[Section]:
    """The report's sections (without provenance and figures); ``protocol`` 'map-view' scores
    only the perturbation target (a clean map view is the vertex's own photo)."""
    acc = aggregate(records, "accuracy")
    hop = aggregate(records, "within_1_hop")
    hard = aggregate(records, "accuracy_difficult")
    ms = aggregate(records, "mean_update_ms")
    methods = sorted({r["method"] for r in records})
    worlds = sorted({r["world"] for r in records})
    conditions = [c for c in ("clean", *PERTURBED) if any(r["condition"] == c for r in records)]
    sections: list[Section] = []

    main_rows = []
    for m in ("bpl", *BASELINES):
        if ("clean", m) not in acc:
            continue
        name, p_all, p_hard = PAPER_LOCALIZATION["main"][m]
        main_rows.append(
            [
                m,
                name,
                _cell(acc, "clean", m),
                fmt(p_all, 4),
                _cell(hard, "clean", m),
                fmt(p_hard, 4),
                _cell(hop, "clean", m),
                _cell(ms, "clean", m, 2),
            ]
        )
    sections.append(
        Section(
            "BPL vs baselines (clean query streams)",
            [
                f"Mean ± std over {len(worlds)} world(s) of the per-world accuracy (share of frames whose MAP "
                "estimate is the frame's ground-truth node). Difficult frames: at junctions and on loops, as "
                "the streams mark them. The paper's numbers come from its own scenes and VPR model. "
                + _jump_note(records)
            ],
            [
                "method",
                "paper row",
                "accuracy",
                "paper",
                "difficult frames",
                "paper (difficult)",
                "within 1 hop",
                "ms / update",
            ],
            main_rows,
        )
    )

    abl_rows = []
    for m in ABLATION_ORDER:
        if ("clean", m) not in acc:
            continue
        paper = PAPER_LOCALIZATION["ablation"].get(m)
        abl_rows.append(
            [
                m,
                _note(m),
                _cell(acc, "clean", m),
                f"{fmt(paper[1], 4)} ({paper[0]})" if paper else "—",
                _cell(hop, "clean", m),
            ]
        )
    if abl_rows:
        sections.append(
            Section(
                "BPL ablation (clean query streams)",
                [
                    "K = diffusion hops of the transition (our default K = 3; the paper's ablation table "
                    "varies k = 1..5 and its best is k = 1). The paper's 'no adaptive fusion' row uses "
                    "k = 1; ours (bpl-fixed) keeps K = 3."
                ],
                ["method", "what", "accuracy", "paper", "within 1 hop"],
                abl_rows,
            )
        )

    cond_methods = [m for m in (*BASELINES, "bpl") if any((c, m) in acc for c in PERTURBED)]
    if cond_methods and any(c in conditions for c in PERTURBED):
        rows = []
        for c in conditions:
            row = [c]
            for m in cond_methods:
                p = PAPER_LOCALIZATION["conditions"].get(c, {}).get(m)
                row.append(_cell(acc, c, m) + (f" (paper {fmt_pm(p[0], p[1], 3)})" if p else ""))
            rows.append(row)
        avg = ["average of the 4 perturbations"]
        for m in cond_methods:
            mean, std = _mean_std(_pooled(acc, m))
            p = PAPER_LOCALIZATION["conditions"]["average"][m]
            avg.append(f"{fmt_pm(mean, std, 3)} (paper {fmt_pm(p[0], p[1], 3)})")
        rows.append(avg)
        sections.append(
            Section(
                "Query perturbations",
                [
                    "Conditions apply to the query stream only (pipeline/sim/perturb.py). Cells: mean ± std over "
                    "worlds; the average row pools the four perturbations over all worlds."
                ],
                ["condition", *[f"{m} ({PAPER_LOCALIZATION['main'][m][0]})" for m in cond_methods]],
                rows,
            )
        )

    sections.append(_targets(acc, clean_targets=protocol != "map-view"))

    world_methods = [m for m in ("bpl", *BASELINES) if ("clean", m) in acc]
    frames = defaultdict(int)
    vertices: dict[str, int] = {}
    for r in records:
        if r["condition"] == "clean" and r["method"] == "bpl":
            frames[r["world"]] += r["frames"]
            vertices[r["world"]] = r["vertices"]
    oracle = aggregate([r for r in records if r["condition"] == "clean" and r["method"] == "bpl"], "pose_oracle")
    oracle_w = (oracle.get(("clean", "bpl")) or {"worlds": {}})["worlds"]
    support = aggregate([r for r in records if r["condition"] == "clean" and r["method"] == "bpl"], "route_support")
    support_w = (support.get(("clean", "bpl")) or {"worlds": {}})["worlds"]
    sections.append(
        Section(
            "Per world (clean query streams)",
            [
                "pose oracle: the share of frames a localizer that knows every pose gets right (the map "
                f"image nearest in position among those facing within {ORACLE_MAX_YAW_DEG:.0f}° of the frame), "
                "the ceiling of image retrieval under this metric"
                + (f"; mean {fmt(float(np.mean(list(oracle_w.values()))), 3)}." if oracle_w else " (no poses here)."),
                f"route steps in K = {ROUTE_SUPPORT_HOPS} hops: of the stream's steps from one true node to another, the "
                "share where the map links a vertex of the new node to one of the previous node within K edges, "
                "i.e. where BPL's transition can move prior mass along the route at all (a property of the map)"
                + (
                    f"; mean {fmt(float(np.mean(list(support_w.values()))), 3)}."
                    if support_w
                    else " (no node ground truth here)."
                ),
            ],
            [
                "world",
                "map vertices",
                "query frames",
                "pose oracle",
                f"route steps in {ROUTE_SUPPORT_HOPS} hops",
                *world_methods,
            ],
            [
                [
                    w,
                    str(vertices.get(w, "—")),
                    str(frames.get(w, "—")),
                    fmt(oracle_w.get(w), 3),
                    fmt(support_w.get(w), 3),
                    *[fmt(acc[("clean", m)]["worlds"].get(w), 3) for m in world_methods],
                ]
                for w in worlds
            ],
        )
    )
    for variants in (_pyramid_section(acc, methods, conditions), _verify_section(acc, methods, conditions, records)):
        if variants is not None:
            sections.append(variants)
    other = [
        m
        for m in methods
        if m not in ABLATION_ORDER and m not in BASELINES and split_pyramid(m)[1] == 1 and not _VERIFIED.search(m)
    ]
    if other:
        sections.append(
            Section(
                "Other methods (clean query streams)",
                [],
                ["method", "accuracy", "within 1 hop"],
                [[m, _cell(acc, "clean", m), _cell(hop, "clean", m)] for m in other],
            )
        )
    return sections


def _variant_section(
    acc: dict, methods: list[str], conditions: list[str], base_of: dict[str, str], title: str, note: str
) -> Section | None:
    """Each method beside its variants (``base_of``: variant -> base method, both replayed), per
    condition, with the average over the four perturbations."""
    if not base_of:
        return None
    cols = [m for b in methods if b in base_of.values() for m in (b, *[v for v in base_of if base_of[v] == b])]
    rows = [[c, *[_cell(acc, c, m) for m in cols]] for c in conditions]
    if any(c in conditions for c in PERTURBED):
        avg = ["average of the 4 perturbations"]
        for m in cols:
            mean, std = _mean_std(_pooled(acc, m))
            avg.append(fmt_pm(mean, std, 3))
        rows.append(avg)
    return Section(title, [note], ["condition", *cols], rows)


def _pyramid_section(acc: dict, methods: list[str], conditions: list[str]) -> Section | None:
    """Each method beside its query-pyramid variants (``<name>-pyrS``), per condition."""
    base_of = {m: b for m, (b, levels) in ((m, split_pyramid(m)) for m in methods) if levels > 1 and b in methods}
    note = (
        "`<name>-pyrS`: the method with each query frame also encoded shrunk to 2^-1/2, 1/2, ... of its size "
        "(S scales), a vertex's distance the minimum over the scales after matching each scale's distance "
        "quantiles to the full-size ones (docs/localization.md; not in the paper). Cells: mean ± std over worlds."
    )
    return _variant_section(acc, methods, conditions, base_of, "Query pyramid", note)


_VERIFIED = re.compile(r"-verify(?:-guided)?(?=-|$)")  # bpl-verify, vpr-verify-pyr2, bpl-verify-guided


def _verify_section(
    acc: dict, methods: list[str], conditions: list[str], records: list[dict[str, Any]]
) -> Section | None:
    """Each method beside its verified-likelihood variant (``<name>-verify``), per condition; the note
    states the candidate counts and weights the replays ran with (their summaries' configs)."""
    base_of = {m: _VERIFIED.sub("", m) for m in methods if _VERIFIED.search(m) and _VERIFIED.sub("", m) in methods}
    verified = [r for r in records if _VERIFIED.search(r["method"])]

    def ran_with(key: str, recs: list[dict[str, Any]] = verified) -> str:  # a config field's values over replays
        values = sorted({float(r[key]) for r in recs if r.get(key) is not None})
        return " / ".join(f"{v:g}" for v in values) or "unknown"

    note = (
        f"`<name>-verify`: the method with the verified likelihood: each frame's {ran_with('verify_top')} "
        "nearest map vertices re-scored by matching its local features, at 1, 2^-1/2 and 1/2 of its size, to "
        "theirs with the map's matcher and robust model, the best-verified one gaining a log-likelihood of "
        f"{ran_with('verify_weight')} (localize.verify_weight; docs/localization.md; not in the paper). "
        "Cells: mean ± std over worlds."
    )
    guided = [r for r in verified if r["method"].endswith("-verify-guided")]
    if guided:
        note += (
            f" `<name>-verify-guided`: the same, and before each update also the {ran_with('verify_guided', guided)} "
            "vertices the filter's prediction ranks highest where the nearest miss them (localize.verify_guided; "
            "BPL only)."
        )
    return _variant_section(acc, methods, conditions, base_of, "Verified likelihood", note)


def protocol_tables(records: list[dict[str, Any]]) -> list[Section]:
    """:func:`tables` once per stream protocol present (node paths first), titles prefixed by it."""
    present = [p for p in PROTOCOLS if any(r.get("protocol", "continuous") == p for r in records)]
    if len(present) <= 1:
        return tables(records, protocol=present[0] if present else None)
    out: list[Section] = []
    for p in present:
        for sec in tables([r for r in records if r.get("protocol", "continuous") == p], protocol=p):
            sec.title = f"{PROTOCOLS[p]}: {sec.title}"
            out.append(sec)
    return out


def _targets(acc: dict, clean_targets: bool = True) -> Section:
    """The issue's targets, each with the measured value and whether it is met (without
    ``clean_targets`` only the perturbation target: map views, whose clean frames are the map's
    own photos)."""
    text = []
    bpl = _mean(acc, "clean", "bpl")
    if bpl is not None and not clean_targets:
        text.append(
            f"- Clean map views are the map's own photos (BPL {fmt(bpl, 3)}): a check of the replay, not a "
            "target; the clean targets are scored on the node paths."
        )
    elif bpl is not None:
        text.append(
            f"- BPL accuracy ≥ 0.955 averaged over the worlds: {fmt(bpl, 3)} ({'met' if bpl >= 0.955 else 'NOT met'})."
        )
        for m in (*BASELINES, *[k for k in ABLATION_ORDER if k != "bpl"]):
            other = _mean(acc, "clean", m)
            if other is None:
                continue
            if other >= bpl and m in BASELINES:
                text.append(
                    f"- Baseline `{m}` ({METHOD_NOTES[m]}) scores {fmt(other, 3)} ≥ BPL's {fmt(bpl, 3)}: the "
                    "paper's ordering (BPL above every baseline) does not hold here."
                )
            elif other >= bpl:
                text.append(f"- Ablation `{m}` ({_note(m)}) scores {fmt(other, 3)} ≥ the default BPL's {fmt(bpl, 3)}.")
            elif m in BASELINES:
                text.append(f"- BPL above `{m}` ({fmt(other, 3)}): met.")
    pooled = _pooled(acc, "bpl")
    if pooled:
        mean = float(np.mean(pooled))
        text.append(
            f"- BPL ≥ 0.93 averaged over the four perturbations: {fmt(mean, 3)} ({'met' if mean >= 0.93 else 'NOT met'})."
        )
    elif bpl is not None:
        text.append("- Perturbed conditions were not replayed: the ≥ 0.93 target is not measured here.")
    return Section("Targets and ordering against the paper", text or ["No BPL replays found."])


def belief_figure(records: list[dict[str, Any]], out_png: Path, max_worlds: int = 4) -> Path | None:
    """MAP probability, entropy and fusion weight over time for BPL (clean), one panel per world."""
    import pyarrow.parquet as pq

    from pipeline.report.figures import pyplot

    picks = []
    for r in records:
        clean_bpl = r["method"] == "bpl" and r["condition"] == "clean" and Path(r["table"]).is_file()
        if clean_bpl and r["world"] not in {p["world"] for p in picks}:
            picks.append(r)
    picks = picks[:max_worlds]
    if not picks:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(len(picks), 1, figsize=(9, 2.2 * len(picks)), squeeze=False)
    for ax, r in zip(axes[:, 0], picks):
        t = pq.read_table(r["table"], columns=["frame", "map_prob", "entropy", "w_p", "correct"]).to_pydict()
        frame = np.asarray(t["frame"])
        ax.plot(frame, t["map_prob"], label="MAP probability", lw=1.2)
        ax.plot(frame, t["entropy"], label="normalised entropy", lw=1.0)
        ax.plot(frame, t["w_p"], label="w_p", lw=1.0, ls="--")
        wrong = np.array([c is False for c in t["correct"]])
        if wrong.any():
            ax.scatter(frame[wrong], np.full(int(wrong.sum()), 1.02), s=6, c="red", label="wrong node")
        ax.set_ylim(0, 1.06)
        ax.set_ylabel(r["world"])
    axes[0, 0].set_title("BPL belief over time (clean stream)")
    axes[-1, 0].set_xlabel("frame")
    axes[0, 0].legend(loc="lower right", fontsize=7, ncol=4)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def main(
    name: str,
    runs: list[Path],
    out_root: Path = Path("reports/localization"),
    title: str = "",
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``<out_root>/<name>/`` (README.md, index.html, report.json, belief.png); return it."""
    from pipeline.report import html as html_render
    from pipeline.report import machine_info, opening_sections, portable, provenance_section, world_generator
    from pipeline.report import markdown as md_render

    if not runs:
        raise UserError(None, "report needs at least one run directory")
    if not name or "/" in name or name in (".", ".."):
        raise UserError(None, f"report name '{name}' must be a plain folder name")
    meta = dict(meta or {})
    meta.setdefault("git_commit", git_commit())  # before this report rewrites its own files
    records = collect(runs)
    out = Path(out_root) / name
    out.mkdir(parents=True, exist_ok=True)
    walls = [r["wall_s"] for r in records]
    if "wall_time_s" not in meta and walls and all(w is not None for w in walls):
        meta["wall_time_s"] = float(sum(walls))
        meta["wall_time_source"] = f"sum of the {len(walls)} replays' wall time: query encoding + filter"
    roots = sorted({r["dataset"] for r in records if r["dataset"]})
    worlds = [{"gt": root, **world_generator(Path(root))} for root in roots]  # for the provenance
    sections = [*opening_sections(meta), provenance_section(meta, worlds, machine_info())]
    sections += protocol_tables(records)
    if belief_figure(records, out / "belief.png"):
        sections.append(Section("Figures", figures=[("belief.png", "BPL belief over time; red dots: wrong node")]))
    title = title or f"Localization report {name}"
    (out / "README.md").write_text(md_render.render(title, sections))
    (out / "index.html").write_text(html_render.render(title, sections))
    write_json(out / "report.json", portable({"title": title, "records": records, "meta": meta}))
    log.info("localization report written to %s (%d replays)", out, len(records))
    return out
