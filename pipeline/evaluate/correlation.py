"""Pearson r between global-descriptor similarity and verified inliers (paper Fig. "descriptors as proxies").

Similarity of a pair is the cosine of its two L2-normalised descriptors, recovered from the stored
L2 distance ``d`` as ``s = 1 - d^2 / 2`` (range [-1, 1]). The samples are the verified pairs
(``verified.parquet``: all within d_VPR, a range-restricted sample) plus the calibration samples
(``calibration_samples.parquet``: one anchor against every image, so low-similarity pairs are
present too). A pair in both keeps its verified row; anchor-vs-itself rows are dropped. r is
reported for the union and for each source, with the number of pairs and the two-sided p-value.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import RunLayout, file_fingerprint, fingerprint, read_table, write_json
from pipeline.errors import UserError

__all__ = ["main", "pair_samples", "pearson", "pearson_descriptor_inliers", "run_label", "similarity_from_distance"]

log = logging.getLogger(__name__)


def similarity_from_distance(distance: np.ndarray) -> np.ndarray:
    """Cosine similarity of unit vectors from their L2 distance: ``1 - d^2 / 2``. distance: [P]."""
    d = np.asarray(distance, dtype=np.float64)
    return 1.0 - 0.5 * d * d


def pearson(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Pearson r and p-value; r is None when there are fewer than 3 pairs or one side is constant."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = int(x.size)
    if n < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return {"r": None, "p_value": None, "pairs": n}
    res = stats.pearsonr(x, y)
    return {"r": float(res.statistic), "p_value": float(res.pvalue), "pairs": n}


def pair_samples(run: RunLayout) -> dict[str, np.ndarray]:
    """(similarity [P], inliers [P], source [P] 'verified'|'calibration') over the run's verified pairs
    plus its calibration samples (deduplicated, verified rows first)."""
    sims, inl, src, keys = [], [], [], []
    base = np.int64(1 << 31)
    if run.verified.is_file():
        t = read_table(run.verified, "verified", columns=["i", "j", "distance", "inliers"])
        i = t.column("i").to_numpy().astype(np.int64)
        j = t.column("j").to_numpy().astype(np.int64)
        keys.append(np.minimum(i, j) * base + np.maximum(i, j))
        sims.append(similarity_from_distance(t.column("distance").to_numpy()))
        inl.append(t.column("inliers").to_numpy().astype(np.float64))
        src.append(np.full(t.num_rows, "verified", dtype=object))
    if run.calibration_samples.is_file():
        t = read_table(
            run.calibration_samples, "calibration_samples", columns=["anchor", "image_id", "distance", "inliers"]
        )
        a = t.column("anchor").to_numpy().astype(np.int64)
        b = t.column("image_id").to_numpy().astype(np.int64)
        keep = a != b
        keys.append((np.minimum(a, b) * base + np.maximum(a, b))[keep])
        sims.append(similarity_from_distance(t.column("distance").to_numpy())[keep])
        inl.append(t.column("inliers").to_numpy().astype(np.float64)[keep])
        src.append(np.full(int(keep.sum()), "calibration", dtype=object))
    if not keys:
        raise UserError(run.root, "has neither verified.parquet nor calibration_samples.parquet: build it first")
    k = np.concatenate(keys)
    _, first = np.unique(k, return_index=True)  # first occurrence: verified rows come first
    first = np.sort(first)
    return {
        "similarity": np.concatenate(sims)[first],
        "inliers": np.concatenate(inl)[first],
        "source": np.concatenate(src)[first],
    }


def run_label(run: RunLayout) -> dict[str, str]:
    """Encoder, extractor and preset of a run from run.json (folder name when run.json is absent)."""
    label = {"run": run.root.name, "encoder": "unknown", "extractor": "unknown", "preset": "unknown"}
    if run.run_json.is_file():
        from pipeline.artifacts import read_json

        info = read_json(run.run_json)
        cfg = info.get("config") or {}
        label["encoder"] = str((cfg.get("descriptors") or {}).get("encoder", "unknown"))
        label["extractor"] = str((cfg.get("features") or {}).get("extractor", "unknown"))
        label["preset"] = str(info.get("preset", cfg.get("preset", "unknown")))
    return label


def pearson_descriptor_inliers(run: RunLayout) -> dict[str, Any]:
    """Pearson r of descriptor similarity vs verified inliers for one run (see the module docstring)."""
    s = pair_samples(run)
    out: dict[str, Any] = dict(run_label(run))
    out.update(pearson(s["similarity"], s["inliers"]))
    for source in ("verified", "calibration"):
        m = s["source"] == source
        out[source] = pearson(s["similarity"][m], s["inliers"][m])
    out["similarity"] = "1 - d^2/2 (cosine of L2-normalised descriptors)"
    return out


def main(runs: list[Path], out_dir: Path) -> Path:
    """r for each run (grouped by encoder) -> out_dir/correlation.json + out_dir/correlation.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results, samples = [], []
    for r in runs:
        run = RunLayout(Path(r))
        res = pearson_descriptor_inliers(run)
        res["path"] = str(run.root)
        results.append(res)
        samples.append(pair_samples(run))
    by_encoder: dict[str, list[float]] = {}
    for res in results:
        if res["r"] is not None:
            by_encoder.setdefault(res["encoder"], []).append(res["r"])
    summary = {
        enc: {"mean_r": float(np.mean(v)), "std_r": float(np.std(v)), "runs": len(v)} for enc, v in by_encoder.items()
    }
    n = len(results)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, res, s in zip(axes.ravel(), results, samples):
        for source, colour in (("calibration", "tab:orange"), ("verified", "tab:blue")):
            m = s["source"] == source
            ax.scatter(s["inliers"][m], s["similarity"][m], s=6, alpha=0.5, c=colour, label=source)
        r = "n/a" if res["r"] is None else f"{res['r']:.3f}"
        ax.set_title(f"{res['run']} ({res['encoder']})\nPearson r = {r}", fontsize=9)
        ax.set_xlabel("verified inliers")
        ax.set_ylabel("descriptor similarity")
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    png = out_dir / "correlation.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    inputs = {
        res["path"]: [file_fingerprint(p) for p in (RunLayout(Path(res["path"])).verified,) if p.is_file()]
        for res in results
    }
    path = write_json(
        out_dir / "correlation.json",
        {"runs": results, "by_encoder": summary, "figure": png.name},
        input_fingerprint=fingerprint(inputs),
    )
    log.info("correlation of %d run(s) -> %s", n, path)
    return path
