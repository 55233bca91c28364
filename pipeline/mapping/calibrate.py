"""Stage 3: one-shot calibration of the inlier threshold tau and the retrieval radius d_VPR (RAVEL).

Two anchors probe the collection: q0 (a seeded random 'ok' image with a descriptor, or
``cfg.calibration.anchor``) and qf, the valid image whose global descriptor is farthest from q0's
(FAISS search over all descriptors, -1 "no result" labels excluded). Each anchor is matched against
every other image with the verification matcher and RANSAC (:func:`pipeline.mapping.verify.verify_pairs`, so
the results also seed the verification cache). The pooled inlier counts are split by 2-means
(``faiss.Kmeans``, k = 2, seeded; with ``cluster_zeros = False`` only the counts >= 1 are clustered
and the 0-inlier pairs join S_l): S_h is the cluster with the higher centroid, S_l the other, and

    tau   = (min S_h + max S_l) / 2
    d_VPR = max over the pairs in S_h of the L2 distance between the two global descriptors.

Distances: plain L2 between L2-normalised descriptors (range [0, 2]) everywhere. The paper writes
d_VPR with ||.||_2 but picks qf with the squared norm; the arg-max is the same either way, and we use
plain L2 throughout, so the paper's fallback radius 1.7 is applied as an L2 distance (were it meant as
squared L2 it would be sqrt(1.7) = 1.30 in our units).

Top-k retrieval without verification (the ANN baselines) needs neither value: calibration then matches
nothing and records the fallback values with that reason. Degenerate cases fall back to the paper's tau = 15 and d_VPR = 1.7 (``fallback_used`` is recorded and a
warning logged): calibration disabled, fewer than 2 * min_cluster_size samples, a cluster smaller than
min_cluster_size, centroids closer than min_cluster_gap inliers, or an S_h made only of copies of the
anchors (d_VPR = 0). The anchor-vs-itself pair is never a sample.

Retries (our addition; ``attempts = 1`` is the paper's one shot): when the pooled counts are
degenerate, another anchor pair is drawn (q0 from seed ``seed + k`` at attempt k, qf its farthest
descriptor), matched the same way and its samples are added to the pool, up to ``attempts`` pairs;
only then the fallback values. Measured reason: on a +noise world whose first anchors verified
nothing (all 486 anchor pairs with 0 inliers: blurred anchors keep too few matches) the one-shot
calibration fell back to d_VPR = 1.7, which admits nearly every pair (docs/mapping.md). A fixed
``anchor`` is never replaced.

Outputs: ``calibration.json`` (tau, d_vpr, distance_metric, anchors, fallback_used, fallback_reason,
cluster_sizes, centroids, num_samples), ``calibration_samples.parquet`` and ``calibration.png``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.artifacts import RunLayout, file_fingerprint, fingerprint, is_fresh, read_json, write_json, write_table
from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, CalibrationConfig, Encoder, RetrievalMode, config_hash
from pipeline.errors import UserError
from pipeline.mapping import pinning

__all__ = [
    "Thresholds",
    "anchor_pool",
    "calibration_hash",
    "choose_anchors",
    "derive_thresholds",
    "main",
    "sample_targets",
    "sampling_record",
    "two_means",
]

log = logging.getLogger(__name__)

Thresholds = dict[str, Any]


def choose_anchors(ids: np.ndarray, x: np.ndarray, cc: CalibrationConfig) -> tuple[int, int]:
    """(q0, qf): q0 seeded random (or ``cc.anchor``), qf the farthest valid descriptor from q0.

    ids: [N] image ids, x: [N x D] float32 unit descriptors. FAISS search over all N (``faiss.knn``,
    without an index copy of x); invalid (-1)
    labels and q0 itself are excluded. Ties in distance go to the smaller image id.
    """
    import faiss

    if len(ids) < 2:
        raise UserError("descriptors.parquet", f"calibration needs at least 2 images with descriptors, got {len(ids)}")
    if cc.anchor >= 0:
        hit = np.nonzero(ids == cc.anchor)[0]
        if len(hit) == 0:
            raise UserError("calibration.anchor", f"image_id {cc.anchor} is not an 'ok' image with a descriptor")
        r0 = int(hit[0])
    else:
        r0 = int(np.random.default_rng(cc.seed).integers(len(ids)))
    # faiss.knn searches x in place (no index copy of N x D): the same distances as IndexFlatL2.search
    d2, lab = faiss.knn(np.ascontiguousarray(x[r0 : r0 + 1]), x, len(ids))
    d2, lab = d2[0], lab[0]
    ok = (lab >= 0) & (lab != r0)
    d2, lab = d2[ok], lab[ok]
    far = np.lexsort((ids[lab], -d2))[0]
    return int(ids[r0]), int(ids[lab[far]])


def two_means(values: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """2-means of 1-D ``values`` [n] with faiss.Kmeans; returns (labels [n] with 1 = high cluster, centroids [2] (low, high))."""
    from pipeline.mapping.prune import kmeans_1d

    lab, cent = kmeans_1d(values, 2, seed, nredo=5)
    hi = int(np.argmax(cent))
    labels = (lab == hi).astype(np.int64)
    return labels, np.array([cent[1 - hi], cent[hi]])


def derive_thresholds(inliers: np.ndarray, distances: np.ndarray, cc: CalibrationConfig) -> Thresholds:
    """tau and d_VPR from pooled samples (inliers [n], L2 distances [n]); falls back when degenerate.

    Returns dict with tau, d_vpr, fallback_used, fallback_reason, cluster_sizes, centroids, labels [n]
    (1 = S_h, 0 = S_l, -1 = no clustering).
    """
    c = np.asarray(inliers, np.float64)
    d = np.asarray(distances, np.float64)
    n = len(c)
    out: Thresholds = {"labels": np.full(n, -1, np.int64), "cluster_sizes": None, "centroids": None}
    # The clustered samples: all of them, or (cluster_zeros = False) those with at least one inlier.
    # A 0 is often not a measured count but the verifier's "fewer than min_matches tentative matches".
    use = np.ones(n, bool) if cc.cluster_zeros else c > 0
    cu, m = c[use], int(use.sum())
    what = "samples" if cc.cluster_zeros else "samples with >= 1 inlier"
    reason = ""
    if not cc.enabled:
        reason = "calibration disabled (calibration.enabled = false)"
    elif m < 2 * max(1, cc.min_cluster_size):
        reason = f"too few {what} ({m} < {2 * max(1, cc.min_cluster_size)} = 2 x min_cluster_size)"
    elif len(np.unique(cu)) < 2:
        reason = f"all {m} {what} have the same inlier count ({cu[0]:g})"
    else:
        if cc.cluster_space not in ("linear", "log"):
            raise UserError("calibration.cluster_space", f"'{cc.cluster_space}' is not one of: linear, log")
        # Inlier counts are heavy-tailed: a few near-duplicate pairs (hundreds of inliers) pull the
        # high centroid so far up that every ordinary overlap (10-30 inliers) lands in S_l. In log
        # space the split falls between "no geometry" and "some geometry" instead.
        lab_u, _ = two_means(np.log1p(cu) if cc.cluster_space == "log" else cu, cc.seed)
        if lab_u.all() or not lab_u.any():
            lab_u, _ = two_means(cu, cc.seed)
        labels = np.zeros(n, np.int64)
        labels[use] = lab_u
        cent = np.array([float(cu[lab_u == 0].mean()), float(cu[lab_u == 1].mean())])
        sizes = {"high": int(lab_u.sum()), "low": int(m - lab_u.sum())}
        if not cc.cluster_zeros:
            sizes["zeros_not_clustered"] = int(n - m)
        out.update(labels=labels, cluster_sizes=sizes, centroids={"low": float(cent[0]), "high": float(cent[1])})
        if min(sizes["high"], sizes["low"]) < cc.min_cluster_size:
            reason = f"a cluster is smaller than min_cluster_size {cc.min_cluster_size} ({sizes})"
        elif cent[1] - cent[0] < cc.min_cluster_gap:
            reason = f"centroids {cent[0]:.1f} and {cent[1]:.1f} are closer than min_cluster_gap {cc.min_cluster_gap}"
        else:
            s_h, s_l = c[labels == 1], c[labels == 0]
            tau = 0.5 * (float(s_h.min()) + float(s_l.max()))
            d_vpr = float(d[labels == 1].max())
            if d_vpr <= 1e-6:
                reason = "the high cluster holds only copies of the anchors (d_VPR = 0)"
            else:
                out.update(tau=tau, d_vpr=d_vpr, fallback_used=False, fallback_reason=None)
                return out
    out.update(tau=float(cc.fallback_tau), d_vpr=float(cc.fallback_d_vpr), fallback_used=True, fallback_reason=reason)
    return out


def _plot(path: Path, samples: pd.DataFrame, th: Thresholds) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.artifacts import atomic_path

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    c = samples["inliers"].to_numpy()
    ax1.hist(c, bins=min(50, max(5, len(np.unique(c)))), color="#4c72b0")
    ax1.axvline(th["tau"], color="#c44e52", ls="--", label=f"tau = {th['tau']:.1f}")
    ax1.set_xlabel("RANSAC inliers (anchor vs image)")
    ax1.set_ylabel("pairs")
    ax1.legend()
    colors = np.where(samples["cluster"].to_numpy() == "high", "#55a868", "#8c8c8c")
    ax2.scatter(samples["distance"], c, s=8, c=colors)
    ax2.axvline(th["d_vpr"], color="#c44e52", ls="--", label=f"d_VPR = {th['d_vpr']:.3f} (L2)")
    ax2.set_xlabel("global descriptor distance (L2)")
    ax2.set_ylabel("RANSAC inliers")
    ax2.legend()
    title = "calibration" + (f" - FALLBACK: {th['fallback_reason']}" if th["fallback_used"] else "")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def sample_targets(ids: np.ndarray, x: np.ndarray, anchor: int, size: int, nearest: float, seed: int = 0) -> np.ndarray:
    """Rows of ``x`` an anchor is matched against: all others, or a sample of about ``size`` of them.

    The sample is the anchor's ``round(nearest * size)`` nearest descriptors (exact FAISS k-NN, where
    its overlaps are) plus seeded random other images up to ``size`` (the rest of the inlier
    distribution). A larger ``size`` gives a superset of a smaller one (same seed), so a widened sample
    only adds pairs. Sorted rows, never the anchor itself.
    """
    import faiss

    n = len(ids)
    r0 = int(np.nonzero(ids == anchor)[0][0])
    if size <= 0 or size >= n - 1:
        return np.delete(np.arange(n), r0)
    k_near = min(n, round(float(nearest) * size) + 1)
    near = np.zeros(0, np.int64)
    if k_near > 1:
        _, lab = faiss.knn(np.ascontiguousarray(x[r0 : r0 + 1]), x, k_near)
        near = lab[0][lab[0] >= 0].astype(np.int64)
    chosen = np.zeros(n, bool)
    chosen[near] = True
    chosen[r0] = False
    order = np.random.default_rng([int(seed), int(anchor)]).permutation(n)
    order = order[(order != r0) & ~chosen[order]]
    chosen[order[: max(0, size - int(chosen.sum()))]] = True
    return np.nonzero(chosen)[0]


def _distances_to(x: np.ndarray, r0: int, rows: np.ndarray, chunk: int = 65_536) -> np.ndarray:
    """L2 distances [len(rows)] from row r0 of x to ``rows``, in chunks (never a copy of all of x)."""
    out = np.empty(len(rows), np.float32)
    for s in range(0, len(rows), chunk):
        out[s : s + chunk] = np.linalg.norm(x[rows[s : s + chunk]] - x[r0], axis=1)
    return out


def anchor_pool(
    ids: np.ndarray,
    x: np.ndarray,
    anchors: list[int],
    cc: CalibrationConfig,
    match: Callable[[pd.DataFrame], pd.DataFrame],
) -> pd.DataFrame:
    """Each anchor matched against every other image, or (more than ``cc.sample_above`` images) a sample.

    ``match(pairs)`` takes pairs (i < j, distance) and returns num_matches and inliers in the same
    order. A sample whose own 2-means is degenerate is widened x4 (only the added pairs are matched)
    until it clusters or covers every image; the log says so. Returns anchor, image_id, distance,
    num_matches, inliers (one row per anchor pair).
    """
    n = len(ids)
    sampled = n > cc.sample_above and 0 < cc.sample_size < n - 1
    size = int(cc.sample_size) if sampled else n
    done = pd.DataFrame(columns=["anchor", "image_id", "distance", "num_matches", "inliers"])
    while True:
        parts = []
        for q in anchors:
            rows = sample_targets(ids, x, q, size if sampled else 0, cc.sample_nearest, cc.seed)
            r0 = int(np.nonzero(ids == q)[0][0])
            dist = _distances_to(x, r0, rows)
            parts.append(pd.DataFrame({"anchor": q, "image_id": ids[rows], "distance": dist}))
        want = pd.concat(parts, ignore_index=True)
        if len(done):
            old = pd.MultiIndex.from_frame(done[["anchor", "image_id"]])
            want = want[~pd.MultiIndex.from_frame(want[["anchor", "image_id"]]).isin(old)]
        log.info(
            "calibration: anchors %s; matching %d anchor pairs%s",
            anchors,
            len(want),
            f" (sample of {size} per anchor, of {n} images)" if sampled else "",
        )
        pairs = pd.DataFrame(
            {
                "i": np.minimum(want["anchor"], want["image_id"]),
                "j": np.maximum(want["anchor"], want["image_id"]),
                "distance": want["distance"],
            }
        )
        res = match(pairs) if len(pairs) else pd.DataFrame({"num_matches": [], "inliers": []})
        want = want.assign(num_matches=res["num_matches"].to_numpy(), inliers=res["inliers"].to_numpy())
        done = pd.concat([done, want], ignore_index=True) if len(done) else want.reset_index(drop=True)
        if not sampled or size >= n - 1:
            break
        th = derive_thresholds(done["inliers"].to_numpy(), done["distance"].to_numpy(), cc)
        if not th["fallback_used"]:
            break
        wider = min(n, 4 * size)
        log.warning(
            "calibration: the sample of %d images per anchor gave no clustering (%s); widening it to %d",
            size,
            th["fallback_reason"],
            wider,
        )
        size = wider
    done = done.sort_values(["anchor", "image_id"], kind="stable") if sampled else done
    return done.reset_index(drop=True).astype({"anchor": np.int64, "image_id": np.int64, "distance": np.float32})


def sampling_record(cc: CalibrationConfig, images: int, samples: pd.DataFrame) -> dict[str, Any]:
    """What the anchors were matched against: all images, or a sample (its size per anchor)."""
    per_anchor = samples.groupby("anchor").size() if len(samples) else pd.Series(dtype=int)
    sampled = images > cc.sample_above and 0 < cc.sample_size < images - 1
    return {
        "sampled": bool(sampled),
        "images": int(images),
        "sample_size": int(cc.sample_size) if sampled else None,
        "pairs_per_anchor": {str(k): int(v) for k, v in per_anchor.items()},
    }


def _anchor_samples(
    cfg: BuildConfig, run: RunLayout, ids: np.ndarray, x: np.ndarray, anchors: list[int]
) -> pd.DataFrame:
    """Each anchor matched (verification matcher + RANSAC, seeding the verification cache) against
    every other image or a sample (:func:`anchor_pool`): anchor, image_id, distance, num_matches, inliers."""
    from pipeline.mapping.verify import verify_pairs

    def match(pairs: pd.DataFrame) -> pd.DataFrame:
        return verify_pairs(cfg, run, pairs, tag="cal-")[0]

    return anchor_pool(ids, x, anchors, cfg.calibration, match)


def calibration_hash(cfg: BuildConfig) -> str:
    """Config hash of calibration.json: the calibration settings (not ``recompute_growth``, which
    only says when to recompute), the verifier's hash and the retrieval mode."""
    from pipeline.config import to_dict
    from pipeline.mapping.verify import verify_hash

    cc = cfg.calibration
    settings = to_dict(cc)
    settings.pop("recompute_growth", None)
    return config_hash(
        "calibration",
        ALGORITHM_VERSIONS["calibration"],
        settings,
        verify_hash(cfg) if cc.enabled else "",
        cfg.verify.enabled,
        str(cfg.retrieval.mode),
    )


last_decision: list[pinning.Decision] = []  # the decision of the latest main() in this process (for the history)


def _use_pin(cfg_hash: str, run: RunLayout, decision: pinning.Decision) -> Path:
    """Write the installed pin as this run's calibration (its samples and figure too, when recorded)."""
    import shutil

    data = pinning.pinned(run)
    assert data is not None
    fp = fingerprint("pinned", file_fingerprint(run.calibration_pin / "calibration.json"))
    if is_fresh(run.calibration, cfg_hash, fp):
        log.info("calibration: %s", decision.reason)
        return run.calibration
    if data.get("pinned_config_hash") not in (None, cfg_hash):
        log.warning("calibration: the pinned calibration was computed with other settings; using it as asked")
    for name, dst in (
        ("calibration_samples.parquet", run.calibration_samples),
        ("calibration.png", run.calibration_png),
    ):
        src = run.calibration_pin / name
        if src.is_file():
            shutil.copyfile(src, dst)
        else:
            dst.unlink(missing_ok=True)
    log.info("calibration: tau = %.2f, d_VPR = %.4f %s", data["tau"], data["d_vpr"], decision.reason)
    payload = {**data, "status": pinning.PINNED, "decision": decision.reason}
    return write_json(run.calibration, payload, config_hash=cfg_hash, input_fingerprint=fp)


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Calibrate tau and d_VPR; writes run.calibration, run.calibration_samples and run.calibration_png.

    Whether to compute at all is :func:`pipeline.mapping.pinning.decide`: a RUN keeps its
    calibration across builds (``kept``), uses an installed pin (``pinned``), or computes it
    (``computed``: first build, ``--recalibrate``, growth past ``recompute_growth``, settings changed).
    """
    from pipeline.mapping.retrieve import load_descriptors

    cc = cfg.calibration
    cfg_hash = calibration_hash(cfg)
    decision = pinning.decide(cfg, run, cfg_hash)
    last_decision[:] = [decision]
    if decision.action == pinning.PINNED:
        return _use_pin(cfg_hash, run, decision)
    if decision.action == pinning.KEEP:
        log.info("calibration kept: %s", decision.reason)
        return run.calibration
    log.info("calibration: computing (%s)", decision.reason)
    fp = fingerprint(file_fingerprint(run.images), file_fingerprint(run.descriptors))
    recorded = is_fresh(run.calibration, cfg_hash, fp) and "computed_on" in read_json(run.calibration)
    if recorded and run.calibration_samples.exists():
        log.info("calibration.json is up to date; skipping")
        pinning.clear_request(run)
        return run.calibration
    t0 = time.perf_counter()
    ids, x = load_descriptors(run)
    samples = pd.DataFrame(
        {
            "anchor": pd.Series(dtype=np.int32),
            "image_id": pd.Series(dtype=np.int32),
            "distance": pd.Series(dtype=np.float32),
        }
    )
    anchors: list[int] = []
    unused = not cfg.verify.enabled and cfg.retrieval.mode == RetrievalMode.TOPK
    tries = 0
    if cc.enabled and not unused and len(ids) >= 2:
        if cc.attempts < 1:
            raise UserError("calibration.attempts", f"must be >= 1, got {cc.attempts}")
        pool = []
        while True:
            q0, qf = choose_anchors(ids, x, replace(cc, seed=cc.seed + tries))
            tries += 1
            fresh = [q for q in (q0, qf) if q not in anchors]
            anchors += fresh
            if fresh:  # a pair drawn again adds nothing
                pool.append(_anchor_samples(cfg, run, ids, x, fresh))
            samples = pd.concat(pool, ignore_index=True)
            th = derive_thresholds(samples["inliers"].to_numpy(), samples["distance"].to_numpy(), cc)
            if not th["fallback_used"] or tries >= cc.attempts or cc.anchor >= 0:
                break
            log.warning(
                "calibration: anchors %s gave no clustering (%s); trying another pair", anchors, th["fallback_reason"]
            )
    else:
        samples["num_matches"] = pd.Series(dtype=np.int32)
        samples["inliers"] = pd.Series(dtype=np.int32)
        th = derive_thresholds(samples["inliers"].to_numpy(), samples["distance"].to_numpy(), cc)
    if unused and cc.enabled:
        th["fallback_reason"] = "not needed: top-k retrieval without verification uses neither tau nor d_VPR"
    samples["cluster"] = np.where(th["labels"] == 1, "high", np.where(th["labels"] == 0, "low", "none"))
    if th["fallback_used"]:
        log.warning("calibration fell back to tau = %g, d_VPR = %g: %s", th["tau"], th["d_vpr"], th["fallback_reason"])
    seconds = time.perf_counter() - t0
    log.info(
        "calibration: tau = %.2f inliers, d_VPR = %.4f (L2) from %d samples in %.1f s",
        th["tau"],
        th["d_vpr"],
        len(samples),
        seconds,
    )
    write_table(
        run.calibration_samples,
        "calibration_samples",
        {
            c: samples[c].to_numpy() if c != "cluster" else samples[c].tolist()
            for c in ("anchor", "image_id", "distance", "num_matches", "inliers", "cluster")
        },
        config_hash=cfg_hash,
        input_fingerprint=fp,
    )
    _plot(run.calibration_png, samples, th)
    payload = {
        "tau": th["tau"],
        "d_vpr": th["d_vpr"],
        "distance_metric": "l2",
        "anchors": anchors,
        "fallback_used": th["fallback_used"],
        "fallback_reason": th["fallback_reason"],
        "cluster_sizes": th["cluster_sizes"],
        "centroids": th["centroids"],
        "num_samples": len(samples),
        "sampling": sampling_record(cc, len(ids), samples),
        "attempts": tries,
        "matcher": str(cfg.verify.matcher),
        "ransac": str(cfg.verify.ransac),
        "seconds": round(seconds, 3),
        "note": "d_vpr is a plain L2 distance between L2-normalised descriptors (range [0, 2])",
        "status": pinning.COMPUTED,
        "decision": decision.reason,
        "computed_on": {"images": len(ids), "image_ids": [int(i) for i in ids]},
        "vocabulary_sha256": pinning.vocabulary_digest(run.vocabulary)
        if cfg.descriptors.encoder == Encoder.VLAD
        else None,
    }
    out = write_json(run.calibration, payload, config_hash=cfg_hash, input_fingerprint=fp)
    pinning.clear_request(run)
    return out
