"""The report's document model (sections of tables), its Markdown rendering, and the paper's tables.

A report is a list of :class:`Section` (heading, text, one table, figures). ``render`` writes it as
GitHub-readable Markdown; :mod:`pipeline.report.html` renders the same sections as HTML, so the two
files never disagree.

:data:`PAPER` holds the numbers of the ULVN paper's mapping tables (main text and appendix), typed
in from ``reference/ulvn-paper.tex``; :func:`paper_tables` aggregates our runs into the same
tables and puts the paper's numbers beside ours.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "METRICS",
    "PAPER",
    "Section",
    "aggregate",
    "category_of",
    "fmt",
    "fmt_pm",
    "method_key",
    "paper_tables",
    "render",
]

METRICS = ("precision", "recall", "f1", "accuracy")


@dataclass
class Section:
    """One part of a report: a heading, optional paragraphs, an optional table and figures."""

    title: str
    text: list[str] = field(default_factory=list)
    headers: list[str] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (file name, caption)
    level: int = 2


# --- the paper's numbers (image-level P, R, F1, Acc on the ten GRScenes worlds) -------------------
# Main-text tables: mean over the ten scenes. Appendix tables: (mean, std) per category.
PAPER: dict[str, Any] = {
    "ravel": {  # Table "Comparison of different retrieval baselines and our method on GRScenes"
        "VGGT": (0.1599, 0.1659, 0.1629, 0.9931),
        "PlaceNav top 2": (0.5262, 0.7113, 0.6043, 0.9948),
        "PlaceNav top 5": (0.2699, 0.7655, 0.3731, 0.9853),
        "ViNT top 2": (0.5201, 0.6775, 0.5815, 0.9946),
        "ViNT top 5": (0.2660, 0.8246, 0.3806, 0.9816),
        "RAVEL (Ours)": (0.7104, 0.7656, 0.7365, 0.9970),
    },
    "ablation": {  # Table "Quantitative evaluation of topological graph construction on GRScenes"
        "Top-k ANN": (0.1245, 0.9121, 0.2156, 0.9584),
        "RAVEL w/o (MSF, AVP tau)": (0.3676, 0.7177, 0.4496, 0.9898),
        "RAVEL w/o MSF": (0.6910, 0.4220, 0.5157, 0.9956),
        "RAVEL (Ours)": (0.7104, 0.7656, 0.7365, 0.9970),
    },
    "noise": {  # Table "Robustness of RAVEL": values and relative change vs the clean run, %
        "RAVEL+noise": ((0.6703, 0.7072, 0.6882, 0.9963), (-5.64, -7.63, -6.56, -0.07)),
        "CosPlace top 2+noise": ((0.4592, 0.6615, 0.5420, 0.9936), (-12.73, -7.00, -10.29, -0.12)),
        "CosPlace top 5+noise": ((0.2192, 0.7739, 0.3416, 0.9826), (-18.78, 1.10, -8.44, -0.27)),
        "ViNT top 2+noise": ((0.4197, 0.6064, 0.4961, 0.9913), (-19.30, -10.49, -15.70, -0.33)),
        "ViNT top 5+noise": ((0.2065, 0.7976, 0.3281, 0.9769), (-22.36, -3.27, -18.43, -0.48)),
    },
    "per_category": {  # Appendix table "Detailed comparison evaluation ...": (mean, std) per metric
        "commercial": {
            "PlaceNav top 2": ((0.5078, 0.0453), (0.6803, 0.0604), (0.5682, 0.0477), (0.9943, 0.0011)),
            "PlaceNav top 5": ((0.2324, 0.0262), (0.7878, 0.0479), (0.3587, 0.0265), (0.9857, 0.0022)),
            "ViNT top 2": ((0.5291, 0.0724), (0.6839, 0.1021), (0.5962, 0.0701), (0.9951, 0.0013)),
            "ViNT top 5": ((0.2823, 0.1686), (0.8239, 0.0410), (0.3882, 0.1522), (0.9862, 0.0059)),
            "RAVEL (Ours)": ((0.7012, 0.0886), (0.7687, 0.0599), (0.7328, 0.0756), (0.9972, 0.0011)),
        },
        "home": {
            "PlaceNav top 2": ((0.5446, 0.0390), (0.7224, 0.0690), (0.6203, 0.0478), (0.9946, 0.0018)),
            "PlaceNav top 5": ((0.3075, 0.1192), (0.8032, 0.0590), (0.4149, 0.0491), (0.9850, 0.0060)),
            "ViNT top 2": ((0.4752, 0.1361), (0.6910, 0.1406), (0.6062, 0.0857), (0.9935, 0.0022)),
            "ViNT top 5": ((0.1502, 0.0714), (0.8281, 0.0672), (0.3289, 0.1095), (0.9761, 0.0094)),
            "RAVEL (Ours)": ((0.7196, 0.1291), (0.7625, 0.1217), (0.7402, 0.1252), (0.9967, 0.0016)),
        },
        "all": {
            "PlaceNav top 2": ((0.5262, 0.0503), (0.7113, 0.0805), (0.6043, 0.0606), (0.9948, 0.0014)),
            "PlaceNav top 5": ((0.2699, 0.0915), (0.7655, 0.1584), (0.3731, 0.0244), (0.9853, 0.0052)),
            "ViNT top 2": ((0.5201, 0.0718), (0.6775, 0.1252), (0.5815, 0.0724), (0.9946, 0.0015)),
            "ViNT top 5": ((0.2660, 0.1540), (0.8246, 0.0560), (0.3806, 0.1329), (0.9816, 0.0108)),
            "RAVEL (Ours)": ((0.7104, 0.1048), (0.7656, 0.0905), (0.7365, 0.0976), (0.9970, 0.0013)),
        },
    },
    "ablation_per_category": {  # Appendix table "Detailed quantitative evaluation ..."
        "home": {
            "Top-k ANN": ((0.1537, 0.0551), (0.8898, 0.1095), (0.2598, 0.0835), (0.9673, 0.0106)),
            "RAVEL w/o (MSF, AVP tau)": ((0.4625, 0.1459), (0.6177, 0.1604), (0.5070, 0.0754), (0.9929, 0.0020)),
            "RAVEL w/o MSF": ((0.7198, 0.1075), (0.3521, 0.0492), (0.4705, 0.0564), (0.9951, 0.0016)),
            "RAVEL (Ours)": ((0.7196, 0.1291), (0.7625, 0.1217), (0.7402, 0.1252), (0.9967, 0.0016)),
        },
        "commercial": {
            "Top-k ANN": ((0.0953, 0.0341), (0.9343, 0.0274), (0.1713, 0.0554), (0.9496, 0.0220)),
            "RAVEL w/o (MSF, AVP tau)": ((0.2728, 0.1145), (0.8177, 0.0978), (0.3922, 0.0967), (0.9868, 0.0050)),
            "RAVEL w/o MSF": ((0.6621, 0.1202), (0.4920, 0.0981), (0.5609, 0.0984), (0.9962, 0.0011)),
            "RAVEL (Ours)": ((0.7012, 0.0886), (0.7687, 0.0599), (0.7328, 0.0756), (0.9972, 0.0011)),
        },
        "all": {
            "Top-k ANN": ((0.1245, 0.0530), (0.9121, 0.0788), (0.2156, 0.0815), (0.9584, 0.0188)),
            "RAVEL w/o (MSF, AVP tau)": ((0.3676, 0.1590), (0.7177, 0.1637), (0.4496, 0.1017), (0.9898, 0.0048)),
            "RAVEL w/o MSF": ((0.6910, 0.1117), (0.4220, 0.1039), (0.5157, 0.0894), (0.9956, 0.0014)),
            "RAVEL (Ours)": ((0.7104, 0.1048), (0.7656, 0.0905), (0.7365, 0.0976), (0.9970, 0.0013)),
        },
    },
    "calibration": {  # appendix "Adaptive Parameter Sensitivity Analysis" (GRScenes, MegaLoc + LightGlue)
        "tau_mean": 205.40,
        "tau_range": 490.00,
        "d_vpr_mean": 1.68,
        "edge_weight_mean": 684.19,
    },
}

# our method key -> (label, paper row in "ravel"/"ablation"/"noise" tables)
METHOD_ROWS: dict[str, dict[str, str]] = {
    "ravel": {"label": "RAVEL", "ravel": "RAVEL (Ours)", "ablation": "RAVEL (Ours)", "noise": "RAVEL+noise"},
    "top2": {"label": "Top-2 retrieval", "ravel": "PlaceNav top 2", "noise": "CosPlace top 2+noise"},
    "top5": {"label": "Top-5 retrieval", "ravel": "PlaceNav top 5", "noise": "CosPlace top 5+noise"},
    "topk-ann": {"label": "Top-k ANN", "ablation": "Top-k ANN"},
    "no-msf-avp": {"label": "RAVEL w/o (MSF, AVP tau)", "ablation": "RAVEL w/o (MSF, AVP tau)"},
    "no-msf": {"label": "RAVEL w/o MSF", "ablation": "RAVEL w/o MSF"},
}
_BASELINES = ("top2", "top5", "topk-ann", "no-msf-avp", "no-msf", "hloc")


# preset parts that make RAVEL another method than the paper's RAVEL row: part -> key suffix
_RAVEL_VARIANTS = {"loop-factor": "factor", "loop-kmeans": "kmeans", "cnn-gem": "cnn-gem"}
# preset parts that change how tau is calibrated: they mark every calibrated method, baselines included
_CALIBRATION_VARIANTS = {"nonzero-tau": "nz"}


def method_key(preset: str) -> str:
    """Which paper method a preset (possibly chained, ``fast+no-msf``) stands for: the last
    baseline/ablation part of the chain, else ``ravel``, or ``ravel-<variant>`` when the chain
    changes the loop rule or the global encoder (``fast+loop-factor`` -> ``ravel-factor``,
    ``fast+cnn-gem`` -> ``ravel-cnn-gem``): those runs stay out of the RAVEL row. A calibration
    variant marks baselines too (``fast+no-msf+nonzero-tau`` -> ``no-msf-nz``)."""
    parts = [p for p in str(preset).split("+") if p]
    calib = [_CALIBRATION_VARIANTS[p] for p in parts if p in _CALIBRATION_VARIANTS]
    for part in reversed(parts):
        if part in _BASELINES:
            return "-".join([part, *calib])
    variants = [_RAVEL_VARIANTS[p] for p in parts if p in _RAVEL_VARIANTS]
    return "-".join(["ravel", *variants, *calib])


_KEY_LABELS = {"hloc": "hloc top-20"}
_SUFFIX_LABELS = {"factor": "factor loops", "kmeans": "k-means loops", "cnn-gem": "CNN-GeM", "nz": "tau non-zero"}


def method_label(key: str) -> str:
    """The name the tables give a method key (:func:`method_key`): ``no-msf`` -> ``RAVEL w/o MSF``,
    ``ravel-factor`` -> ``RAVEL (factor loops)``, ``no-msf-nz`` -> ``RAVEL w/o MSF (tau non-zero)``;
    a ``[variant]`` suffix is kept. Keys it does not know are returned as they are."""
    key, _, variant = str(key).partition(" [")
    tail = f" [{variant}" if variant else ""
    if key in METHOD_ROWS:
        return METHOD_ROWS[key]["label"] + tail
    if key in _KEY_LABELS:
        return _KEY_LABELS[key] + tail
    for base in sorted({*METHOD_ROWS, *_KEY_LABELS}, key=len, reverse=True):
        if key.startswith(base + "-"):
            parts = key[len(base) + 1 :].split("-")
            words, i = [], 0
            while i < len(parts):  # suffixes may hold dashes themselves (cnn-gem)
                two = "-".join(parts[i : i + 2])
                if two in _SUFFIX_LABELS:
                    words.append(_SUFFIX_LABELS[two])
                    i += 2
                else:
                    words.append(_SUFFIX_LABELS.get(parts[i], parts[i]))
                    i += 1
            name = METHOD_ROWS[base]["label"] if base in METHOD_ROWS else _KEY_LABELS[base]
            return f"{name} ({', '.join(words)})" + tail
    return key + tail


def category_of(world: str) -> str:
    """``home`` / ``commercial`` from a world name like ``home-0`` (else ``other``)."""
    w = str(world).lower()
    for cat in ("home", "commercial"):
        if w.startswith(cat) or f"/{cat}" in w or f"_{cat}" in w:
            return cat
    return "other"


def fmt(x: Any, digits: int = 4) -> str:
    """A number for a table cell ('—' for missing / NaN)."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(v):
        return "—"
    return f"{v:.{digits}f}"


def fmt_pm(mean: Any, std: Any, digits: int = 4) -> str:
    if mean is None:
        return "—"
    return f"{fmt(mean, digits)} ± {fmt(std, digits)}"


def _escape_md(cell: str) -> str:
    return str(cell).replace("|", "\\|").replace("\n", " ")


def render(title: str, sections: Sequence[Section]) -> str:
    """The whole report as Markdown (tables GitHub renders; figures as relative image links)."""
    lines = [f"# {title}", ""]
    for s in sections:
        lines += [f"{'#' * s.level} {s.title}", ""]
        for para in s.text:
            lines += [para, ""]
        if s.headers:
            lines.append("| " + " | ".join(_escape_md(h) for h in s.headers) + " |")
            lines.append("|" + "|".join("---" for _ in s.headers) + "|")
            for row in s.rows:
                lines.append("| " + " | ".join(_escape_md(c) for c in row) + " |")
            lines.append("")
        for name, caption in s.figures:
            lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    return "\n".join(lines).rstrip() + "\n"


# --- aggregation into the paper's tables -----------------------------------------------------------


def _per_world(
    records: Iterable[dict[str, Any]], level: str = "image"
) -> tuple[dict[tuple[str, str, bool], dict[str, float]], dict[str, str]]:
    """Mean of each metric per (method key, world, noise) over repeated runs; and each world's category."""
    values: dict[tuple[str, str, bool], dict[str, list[float]]] = {}
    cat_of_world: dict[str, str] = {}
    for r in records:
        m = r.get(level) if r.get(level) else (r.get("metrics") if level == "image" else None)
        if not m:
            continue
        key = (method_key(r["method"]), str(r["world"]), bool(r.get("noise", False)))
        cat_of_world[str(r["world"])] = r.get("category") or category_of(r["world"])
        values.setdefault(key, {k: [] for k in METRICS})
        for k in METRICS:
            values[key][k].append(float(m[k]))
    means = {key: {k: float(np.mean(v[k])) for k in METRICS} for key, v in values.items()}
    return means, cat_of_world


def aggregate(
    records: Iterable[dict[str, Any]], level: str = "image"
) -> dict[tuple[str, str, bool], dict[str, dict[str, float]]]:
    """Mean of each metric per (method, world, noise) over repeated runs, then per category.

    records: dicts with ``method`` (preset), ``world``, ``category``, ``noise`` (bool) and
    ``metrics`` ({precision, recall, f1, accuracy}, image level). Returns
    {(method_key, category, noise): {metric: {"mean", "std", "worlds"}}} with category in
    home / commercial / other / all ("all" = home + commercial: real collections, category other, are
    kept apart from the simulated worlds' means); std is the sample standard deviation over worlds (0 for one).
    """
    per_world, cat_of_world = _per_world(records, level)
    grouped: dict[tuple[str, str, bool], dict[str, list[float]]] = {}
    for (method, world, noise), vals in per_world.items():
        own = cat_of_world[world]
        for cat in (own, "all") if own != "other" else (own,):  # real collections stay out of the worlds' mean
            g = grouped.setdefault((method, cat, noise), {k: [] for k in METRICS})
            for k in METRICS:
                g[k].append(vals[k])
    out: dict[tuple[str, str, bool], dict[str, dict[str, float]]] = {}
    for key, vals in grouped.items():
        out[key] = {
            k: {
                "mean": float(np.mean(v)),
                "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
                "worlds": len(v),
            }
            for k, v in vals.items()
        }
    return out


def _ours(agg: dict, method: str, cat: str = "all", noise: bool = False) -> dict[str, dict[str, float]] | None:
    return agg.get((method, cat, noise))


def paper_tables(records: Iterable[dict[str, Any]], level: str = "image") -> list[Section]:
    """Our runs aggregated into the paper's mapping tables, the paper's numbers beside ours.

    Tables: RAVEL vs retrieval baselines, ablation, +noise (with the relative change against the
    clean runs of the same method), and per-category mean ± std (baselines and ablation). Our
    top-k baselines use this pipeline's own global descriptor, not PlaceNav/CosPlace/ViNT; the
    paper row they sit beside is named in each row. Rows without runs show '—' for ours.
    """
    records = list(records)
    agg = aggregate(records, level)
    per_world, _ = _per_world(records, level)
    worlds = sorted(
        {
            str(r["world"])
            for r in records
            if r.get("metrics") and (r.get("category") or category_of(r["world"])) != "other"
        }
    )
    note = (
        f"Ours: mean over {len(worlds)} world(s) of the {level}-level metrics (repeated runs of one world "
        "averaged first); paper: GRScenes, 10 worlds, MegaLoc descriptors. Our retrieval baselines use this "
        "pipeline's descriptor, beside the paper's closest row."
    )
    heads = ["Method (ours)", "Paper row"]
    for k in ("P", "R", "F1", "Acc"):
        heads += [f"{k} ours", f"{k} paper"]
    sections: list[Section] = []

    def flat_rows(table: str, methods: Sequence[str], extra_paper: Sequence[str] = ()) -> list[list[str]]:
        rows = []
        for method in methods:
            row_name = METHOD_ROWS[method][table]
            ours = _ours(agg, method)
            paper = PAPER[table][row_name]
            row = [METHOD_ROWS[method]["label"], row_name]
            for n, k in enumerate(METRICS):
                row += [fmt(ours[k]["mean"]) if ours else "—", fmt(paper[n])]
            rows.append(row)
        for row_name in extra_paper:
            paper = PAPER[table][row_name]
            row = ["—", row_name]
            for n in range(4):
                row += ["—", fmt(paper[n])]
            rows.append(row)
        return rows

    sections.append(
        Section(
            f"Paper table ({level} level): RAVEL vs retrieval baselines",
            [note],
            heads,
            flat_rows("ravel", ["top2", "top5", "ravel"], ["ViNT top 2", "ViNT top 5", "VGGT"]),
            level=3,
        )
    )
    sections.append(
        Section(
            f"Paper table ({level} level): ablation",
            [],
            heads,
            flat_rows("ablation", ["topk-ann", "no-msf-avp", "no-msf", "ravel"]),
            level=3,
        )
    )
    noise_rows = []
    for method in ("ravel", "top2", "top5"):
        row_name = METHOD_ROWS[method]["noise"]
        values, change = PAPER["noise"][row_name]
        noisy = _ours(agg, method, noise=True)
        # the clean reference: the same method on the worlds that have a noisy run
        paired = [w for (mk, w, nz) in per_world if mk == method and nz and (mk, w, False) in per_world]
        row = [METHOD_ROWS[method]["label"] + "+noise", row_name]
        for n, k in enumerate(METRICS):
            if noisy:
                cell = fmt(noisy[k]["mean"])
                clean = float(np.mean([per_world[(method, w, False)][k] for w in paired])) if paired else 0.0
                if clean:
                    noisy_paired = float(np.mean([per_world[(method, w, True)][k] for w in paired]))
                    cell += f" ({100.0 * (noisy_paired / clean - 1.0):+.2f}%)"
            else:
                cell = "—"
            row += [cell, f"{fmt(values[n])} ({change[n]:+.2f}%)"]
        noise_rows.append(row)
    sections.append(
        Section(
            f"Paper table ({level} level): robustness (+noise)",
            ["Relative change against the clean runs of the same method; ours on the worlds that have both."],
            heads,
            noise_rows,
            level=3,
        )
    )
    cat_heads = ["Category", "Method (ours)", "Paper row"]
    for k in ("P", "R", "F1", "Acc"):
        cat_heads += [f"{k} ours", f"{k} paper"]
    for table, methods, title in (
        (
            "per_category",
            ("top2", "top5", "ravel"),
            f"Paper table ({level} level): per category, baselines (mean ± std)",
        ),
        (
            "ablation_per_category",
            ("topk-ann", "no-msf-avp", "no-msf", "ravel"),
            f"Paper table ({level} level): per category, ablation (mean ± std)",
        ),
    ):
        rows = []
        for cat in ("home", "commercial", "all"):
            for method in methods:
                row_name = METHOD_ROWS[method]["ravel" if table == "per_category" else "ablation"]
                paper = PAPER[table][cat][row_name]
                ours = _ours(agg, method, cat)
                row = [cat, METHOD_ROWS[method]["label"], row_name]
                for n, k in enumerate(METRICS):
                    row += [fmt_pm(ours[k]["mean"], ours[k]["std"]) if ours else "—", fmt_pm(*paper[n])]
                rows.append(row)
        sections.append(Section(title, [], cat_heads, rows, level=3))
    return sections
