"""Pinned calibration: what a RUN keeps from one build to the next, and when it recomputes it.

A RUN's calibration is its thresholds tau and d_VPR and, with the VLAD encoder, the vocabulary the
descriptors were computed with (d_VPR is a distance between those descriptors, so the two only
make sense together). Once computed they are KEPT by later builds, so a nightly build on a grown
folder matches no anchors and every kept edge keeps its meaning. They are computed again when:

* ``build --recalibrate`` asks for it (the request is a marker file ``RUN/.recalibrate``, so a
  killed build that is rerun without the flag still recomputes);
* the accepted images reached ``calibration.recompute_growth`` times the number calibration was
  computed on (default 2x; 0 = never);
* the calibration settings changed, or calibration.json predates pinning (no ``computed_on``),
  or the vocabulary on disk is not the one calibration.json was computed with.

``build --calibration FILE`` installs a recorded ``calibration.json`` (and the vocabulary files
beside it, checked against the digest recorded in it) into ``RUN/calibration_pin/``; every later
build of that RUN uses it, whatever the growth, until ``--recalibrate``.

:func:`decide` is the one rule; the describe stage (vocabulary) and the calibrate stage (tau,
d_VPR) both ask it, so they always agree within a build.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.artifacts import RunLayout, read_json, read_table
from pipeline.config import BuildConfig, Encoder
from pipeline.errors import UserError

__all__ = [
    "Decision",
    "accepted_images",
    "decide",
    "install_pin",
    "recalibration_requested",
    "request_recalibration",
    "vocabulary_digest",
]

log = logging.getLogger(__name__)

COMPUTED, KEEP, PINNED = "computed", "kept", "pinned"
COMPUTE = COMPUTED


@dataclass(frozen=True)
class Decision:
    """What this build does with the calibration: ``action`` in computed | kept | pinned, and why."""

    action: str
    reason: str
    refit_vocabulary: bool = False  # True when the VLAD vocabulary is fitted again too (--recalibrate, growth)


def _marker(run: RunLayout) -> Path:
    return run.root / ".recalibrate"


def request_recalibration(run: RunLayout) -> None:
    """``--recalibrate``: drop an installed pin and ask the next calibrate stage to recompute."""
    if run.calibration_pin.exists():
        shutil.rmtree(run.calibration_pin)
        log.info("calibration: the pinned calibration of %s is dropped (--recalibrate)", run.root)
    run.root.mkdir(parents=True, exist_ok=True)
    _marker(run).write_text("requested by build --recalibrate\n")


def recalibration_requested(run: RunLayout) -> bool:
    return _marker(run).is_file()


def clear_request(run: RunLayout) -> None:
    _marker(run).unlink(missing_ok=True)


def vocabulary_files(vocabulary: Path) -> list[Path]:
    """The files of a saved vocabulary (centroids, info, PCA) that exist."""
    from pipeline.mapping.descriptors.vlad import Vocabulary

    return [p for p in Vocabulary.paths(vocabulary) if p.is_file()]


def vocabulary_digest(vocabulary: Path) -> str | None:
    """SHA-256 over the vocabulary's numeric files (centroids and PCA), None when there is none."""
    from pipeline.mapping.descriptors.vlad import Vocabulary

    npy, _, pca = Vocabulary.paths(vocabulary)
    if not npy.is_file():
        return None
    h = hashlib.sha256()
    for p in (npy, pca):
        if p.is_file():
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def install_pin(run: RunLayout, file: Path) -> dict[str, Any]:
    """``build --calibration FILE``: copy FILE (and, when it records one, its vocabulary from FILE's
    folder) into ``RUN/calibration_pin/``. Raises UserError when FILE is not a usable record."""
    file = Path(file)
    if not file.is_file():
        raise UserError(file, "calibration file not found")
    try:
        data = read_json(file)
    except UserError as exc:
        raise UserError(file, f"not a calibration.json ({exc.reason})") from None
    for key in ("tau", "d_vpr"):
        if not isinstance(data.get(key), int | float):
            raise UserError(file, f"has no numeric '{key}': not a calibration.json written by build")
    want = data.get("vocabulary_sha256")
    src_vocab = file.parent / "vocabulary.npy"
    if want and vocabulary_digest(src_vocab) != want:
        raise UserError(src_vocab, "missing, or not the vocabulary this calibration was computed with (sha256 differs)")
    pin = run.calibration_pin
    if pin.exists():
        shutil.rmtree(pin)
    tmp = pin.with_name(pin.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    shutil.copyfile(file, tmp / "calibration.json")
    if want:
        for p in vocabulary_files(src_vocab):
            shutil.copyfile(p, tmp / p.name)
    for name in ("calibration_samples.parquet", "calibration.png"):
        if (file.parent / name).is_file():
            shutil.copyfile(file.parent / name, tmp / name)
    (tmp / "source.txt").write_text(str(file.resolve()) + "\n")
    tmp.rename(pin)
    clear_request(run)
    log.info("calibration pinned from %s (tau = %s, d_VPR = %s)", file, data["tau"], data["d_vpr"])
    return data


def pinned(run: RunLayout) -> dict[str, Any] | None:
    """The installed pin's calibration.json (with ``pinned_from``), or None."""
    f = run.calibration_pin / "calibration.json"
    if not f.is_file():
        return None
    data = read_json(f)
    data["pinned_config_hash"] = data.pop("_meta", {}).get("config_hash")
    for key in ("status", "decision", "pinned_from"):
        data.pop(key, None)
    src = run.calibration_pin / "source.txt"
    data["pinned_from"] = src.read_text().strip() if src.is_file() else str(f)
    return data


def accepted_images(run: RunLayout) -> list[int]:
    """image_ids of the accepted images, ascending."""
    t = read_table(run.images, "images", columns=["image_id", "status"]).to_pydict()
    return sorted(int(i) for i, s in zip(t["image_id"], t["status"]) if s == "ok")


def decide(cfg: BuildConfig, run: RunLayout, cfg_hash: str) -> Decision:
    """The rule of this module's docstring. ``cfg_hash``: the calibrate stage's config hash."""
    if recalibration_requested(run):
        return Decision(COMPUTE, "--recalibrate requested", refit_vocabulary=True)
    pin = pinned(run)
    if pin is not None:
        return Decision(PINNED, f"pinned from {pin['pinned_from']} (build --calibration)")
    if not run.calibration.is_file():
        return Decision(COMPUTE, "first calibration of this run")
    try:
        cal = read_json(run.calibration)
    except UserError:
        return Decision(COMPUTE, "calibration.json is unreadable")
    if cal.get("_meta", {}).get("config_hash") != cfg_hash:
        return Decision(COMPUTE, "the calibration settings changed")
    done = cal.get("computed_on")
    if not isinstance(done, dict) or "images" not in done:
        return Decision(COMPUTE, "calibration.json does not record the images it was computed on")
    n_then, n_now = int(done["images"]), len(accepted_images(run))
    growth = float(cfg.calibration.recompute_growth)
    if growth > 0 and n_then > 0 and n_now >= growth * n_then:
        return Decision(
            COMPUTE,
            f"the collection grew from {n_then} to {n_now} images (>= {growth:g}x, calibration.recompute_growth)",
            refit_vocabulary=True,
        )
    if cfg.descriptors.encoder == Encoder.VLAD and cal.get("vocabulary_sha256") not in (
        None,
        vocabulary_digest(run.vocabulary),
    ):
        return Decision(COMPUTE, "the vocabulary is not the one calibration was computed with")
    return Decision(
        KEEP,
        f"computed on {n_then} images, now {n_now} (< {growth:g}x); --recalibrate to recompute",
    )
