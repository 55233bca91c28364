"""``build``: run the RAVEL stages in order on one run directory.

ingest -> features -> describe -> calibrate -> retrieve -> verify -> prune -> [bridge] -> export

(bridge, the second retrieval pass of :mod:`pipeline.mapping.bridge`, runs only with
``retrieval.bridge_k > 0``.)

Each stage is a module with ``main(cfg: BuildConfig, run: RunLayout) -> Path`` that skips its
work when its output is fresh (same config hash and input fingerprint), so a re-run, or a run on a
folder that grew overnight, only does new work. ``run.json`` records the source, the effective
config and its hash, the request (preset + overrides) and per-stage wall times. A run directory
built with another request is refused unless ``force``; one built with the same request under
other defaults (an upgrade) is brought up to date. Two builds on one directory at once are
refused by a lock.
"""

from __future__ import annotations

import datetime as _dt
import importlib
import json
import logging
import os
import platform
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.artifacts import RunLayout, git_commit, read_json, write_json
from pipeline.config import BuildConfig, config_hash, to_dict
from pipeline.errors import NotImplementedStage, UserError
from pipeline.locks import LockBusy, file_lock

__all__ = [
    "STAGES",
    "STAGE_ALIASES",
    "STAGE_NAMES",
    "build_hash",
    "main",
    "print_summary",
    "resolve_source",
    "run_lock",
    "stage_name",
]

log = logging.getLogger(__name__)

# (stage name, module, attribute)
STAGES: list[tuple[str, str, str]] = [
    ("ingest", "pipeline.mapping.ingest", "main"),
    ("features", "pipeline.mapping.features", "main"),
    ("describe", "pipeline.mapping.descriptors", "main"),
    ("calibrate", "pipeline.mapping.calibrate", "main"),
    ("retrieve", "pipeline.mapping.retrieve", "main"),
    ("verify", "pipeline.mapping.verify", "main"),
    ("prune", "pipeline.mapping.prune", "main"),
    ("bridge", "pipeline.mapping.bridge", "main"),
    ("export", "pipeline.mapping.export", "main"),
]
STAGE_NAMES = [s[0] for s in STAGES]
# Names the stages had before they were named like their modules and Snakemake rules (map_<stage>);
# still accepted by --only/--until, and run.json files that use them are read as the new names.
STAGE_ALIASES = {"descriptors": "describe", "retrieval": "retrieve", "graph": "prune"}


def stage_name(name: str) -> str:
    """The stage ``name`` refers to (an old name maps to its new one, with a warning)."""
    if name in STAGE_ALIASES:
        log.warning("stage '%s' is now called '%s'", name, STAGE_ALIASES[name])
        return STAGE_ALIASES[name]
    if name not in STAGE_NAMES:
        raise UserError(None, f"unknown stage '{name}' (stages: {', '.join(STAGE_NAMES)})")
    return name


# Config fields that do not change the map: not in build_hash, not a different request.
_NOT_MAP = ("verify.workers", "verify.scheduler", "verify.chunk_size", "features.device", "features.workers")


def build_hash(cfg: BuildConfig) -> str:
    """Hash of everything that changes the map (not worker counts or scheduler addresses)."""
    d = to_dict(cfg)
    d.pop("preset", None)
    for key in _NOT_MAP:
        section, field = key.split(".")
        d[section].pop(field, None)
    return config_hash(d)


def requested_settings(cfg: BuildConfig) -> dict[str, Any]:
    """What a build asked for: its preset chain and every map setting that differs from that
    preset's value in this version of the code (``section.field`` -> value). A default that changes
    with an upgrade changes the preset's config and the run's alike, so it is not a new request."""
    from pipeline.config import preset_overrides

    overrides = preset_overrides(to_dict(cfg), cfg.preset, _NOT_MAP)
    return json.loads(json.dumps({"preset": cfg.preset, "overrides": overrides}))


def resolve_source(source: Path) -> tuple[Path, Path | None]:
    """(images_root, dataset_root): a dataset directory has images/ and images.parquet."""
    source = Path(source)
    if not source.exists():
        raise UserError(source, "input folder not found")
    if not source.is_dir():
        raise UserError(source, "input must be a folder of images or a dataset directory")
    if (source / "images").is_dir() and (source / "images.parquet").is_file():
        return (source / "images").resolve(), source.resolve()
    return source.resolve(), None


@contextmanager
def run_lock(run: RunLayout) -> Iterator[None]:
    """Exclusive, non-blocking lock on RUN/.lock for the duration of a build (:mod:`pipeline.locks`)."""
    run.root.mkdir(parents=True, exist_ok=True)
    with ExitStack() as held:
        try:
            held.enter_context(file_lock(run.lock, wait=False, record_pid=True))
        except LockBusy:
            raise UserError(run.root, "another build is running on this run directory (locked)") from None
        yield


def _check_run_json(run: RunLayout, cfg: BuildConfig, images_root: Path, force: bool) -> dict[str, Any]:
    """A run directory is reused when it was built with the same request (preset + overrides,
    :func:`requested_settings`): after an upgrade that changes a default, each stage then redoes
    what its own hash says. Another request is refused unless ``force``. A run.json written before
    requests were recorded is compared on the full config hash."""
    bh = build_hash(cfg)
    if run.run_json.is_file():
        info = read_json(run.run_json)
        req = requested_settings(cfg)
        old = info.get("requested")
        if old is not None and old != req and not force:
            keys = sorted(
                k for k in {*old["overrides"], *req["overrides"]} if old["overrides"].get(k) != req["overrides"].get(k)
            )
            what = ([f"preset {old['preset']} -> {req['preset']}"] if old["preset"] != req["preset"] else []) + [
                f"{k}: {old['overrides'].get(k, 'default')} -> {req['overrides'].get(k, 'default')}" for k in keys
            ]
            raise UserError(
                run.root,
                f"was built with other settings ({'; '.join(what)}): use --force to rebuild it, or another --out",
            )
        if old is None and info.get("build_hash") != bh and not force:
            raise UserError(
                run.root,
                f"was built with another config (preset {info.get('preset')}, hash {info.get('build_hash')}; "
                f"now preset {cfg.preset}, hash {bh}): use --force to rebuild it, or another --out",
            )
        if info.get("images_root") != str(images_root) and not force:
            raise UserError(
                run.root, f"was built from {info.get('images_root')}, not {images_root}: use --force or another --out"
            )
        info.pop("_meta", None)
        return info
    return {}


def main(
    cfg: BuildConfig,
    source: Path,
    run_dir: Path,
    *,
    force: bool = False,
    only: str | None = None,
    until: str | None = None,
    scheduler: str | None = None,
    feature_cache: Path | None = None,
    verify_cache: Path | None = None,
    recalibrate: bool = False,
    calibration_file: Path | None = None,
) -> RunLayout:
    """Build (or bring up to date) the map of ``source`` in ``run_dir``.

    ``feature_cache``: a folder shared by several runs (e.g. every method of a benchmark on one
    world): ``RUN/features`` becomes a symlink to it. Safe because the store is keyed on image
    content and feature config, and its writes are atomic. ``verify_cache`` does the same for
    ``RUN/verify_chunks`` (verification results keyed on image content and matcher config), so
    methods that verify the same pairs (calibration anchors, RAVEL and its ablations) match each
    pair once.

    ``recalibrate``: compute tau, d_VPR (and the VLAD vocabulary) again instead of keeping the
    RUN's; ``calibration_file``: use this recorded calibration.json (and its vocabulary) for this
    and every later build of the RUN (:mod:`pipeline.mapping.pinning`). Each finished build adds a
    row to ``RUN/history.parquet``.
    """
    import dataclasses

    from pipeline.mapping import bridge, pinning

    only = None if only is None else stage_name(only)
    until = None if until is None else stage_name(until)
    bridge.check_config(cfg)
    if scheduler:
        cfg = dataclasses.replace(cfg, verify=dataclasses.replace(cfg.verify, scheduler=scheduler))
    images_root, dataset_root = resolve_source(source)
    run = RunLayout(Path(run_dir))
    if recalibrate and calibration_file is not None:
        raise UserError(calibration_file, "--calibration and --recalibrate contradict each other: give one")
    with run_lock(run):
        started_at = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        previous = _check_run_json(run, cfg, images_root, force)
        if calibration_file is not None:
            pinning.install_pin(run, Path(calibration_file))
        if recalibrate:
            pinning.request_recalibration(run)
        info: dict[str, Any] = {
            "pipeline_version": __version__,
            "git_commit": git_commit(),
            "source": str(Path(source).resolve()),
            "images_root": str(images_root),
            "dataset_root": str(dataset_root) if dataset_root else None,
            "preset": cfg.preset,
            "build_hash": build_hash(cfg),
            "requested": requested_settings(cfg),
            "config": to_dict(cfg),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
            "stages": {STAGE_ALIASES.get(k, k): v for k, v in previous.get("stages", {}).items()},
        }
        write_json(run.run_json, info, config_hash=info["build_hash"])
        if feature_cache is not None:
            _link_cache(run.features_dir, Path(feature_cache))
        if verify_cache is not None:
            _link_cache(run.verify_chunks, Path(verify_cache))
        selected = _select(only, until, cfg)
        t_all = time.perf_counter()
        build_start_ns = time.time_ns()
        this_build: dict[str, float] = {}
        decision = None
        for name, module, attr in STAGES:
            if name not in selected:
                continue
            try:
                mod = importlib.import_module(module)
            except ModuleNotFoundError as exc:
                if exc.name and module.startswith(exc.name):
                    raise NotImplementedStage(f"build stage {name}") from None
                raise
            fn = getattr(mod, attr, None)
            if fn is None:
                raise NotImplementedStage(f"build stage {name}")
            log.info("stage %s ...", name)
            started_ns = time.time_ns()
            t0 = time.perf_counter()
            out = fn(cfg, run)
            dt = time.perf_counter() - t0
            if name == "calibrate":
                from pipeline.mapping.calibrate import last_decision

                decision = last_decision[0] if last_decision else None
            now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
            prev = info["stages"].get(name) or {}
            # A stage that found its output up to date left the file as it was: keep the time of the
            # computation that made it, so run.json's stage times say what the map cost.
            kept = isinstance(out, Path) and out.is_file() and out.stat().st_mtime_ns < started_ns
            if kept and "wall_time_s" in prev:
                info["stages"][name] = {**prev, "checked_at": now}
                log.info(
                    "stage %s up to date (computed in %.1f s, %s)", name, prev["wall_time_s"], prev.get("finished_at")
                )
            else:
                info["stages"][name] = {"wall_time_s": round(dt, 3), "finished_at": now}
                log.info("stage %s done in %.1f s", name, dt)
            this_build[name] = round(dt, 3)
            write_json(run.run_json, info, config_hash=info["build_hash"])
        info["wall_time_s"] = round(sum(s["wall_time_s"] for s in info["stages"].values()), 3)
        info["last_build_wall_time_s"] = round(time.perf_counter() - t_all, 3)
        write_json(run.run_json, info, config_hash=info["build_hash"])
        _record_history(run, started_at, build_start_ns, this_build, decision, info["last_build_wall_time_s"])
    return run


def _record_history(
    run: RunLayout,
    started_at: str,
    start_ns: int,
    stage_seconds: dict[str, float],
    decision: Any,
    wall: float,
) -> None:
    """Append this build's row to RUN/history.parquet (:mod:`pipeline.mapping.history`)."""
    from pipeline.artifacts import read_meta, read_table
    from pipeline.mapping import history
    from pipeline.mapping.verify import verify_hash

    changes: dict[str, Any] = {}
    if run.ingest_state.is_file() and run.ingest_state.stat().st_mtime_ns >= start_ns:
        changes = read_meta(run.ingest_state).get("extra", {}).get("changes", {})
    images = 0
    if run.images.is_file():
        images = sum(
            s == "ok" for s in read_table(run.images, "images", columns=["status"]).column("status").to_pylist()
        )
    matched = 0
    info = run.run_info()
    try:
        from pipeline.config import BuildConfig, from_dict

        folder = run.verify_chunks / verify_hash(from_dict(BuildConfig, info["config"], "run.json config"))
        for chunk in folder.glob("chunk-*.parquet") if folder.is_dir() else []:
            if chunk.stat().st_mtime_ns >= start_ns:
                matched += int(read_meta(chunk).get("rows", 0))
    except (UserError, KeyError, OSError):
        pass
    reused = 0
    if run.verified.is_file() and run.verified.stat().st_mtime_ns >= start_ns:
        reused = int(read_meta(run.verified).get("extra", {}).get("reused_pairs", 0) or 0)
    row = history.append(
        run,
        {
            "started_at": started_at,
            "finished_at": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "images": images,
            **{k: int(changes.get(k, 0)) for k in ("added", "changed", "renamed", "removed", "touched")},
            "pairs_verified": matched,
            "pairs_reused": reused,
            "calibration": decision.action if decision is not None else "not run",
            "calibration_reason": decision.reason if decision is not None else "",
            "stage_seconds": stage_seconds,
            "wall_time_s": wall,
        },
    )
    log.info(
        "build %d: %d images (+%d added, %d changed, %d renamed, -%d removed, %d touched), %d pairs matched, "
        "calibration %s, %.1f s",
        row["build"],
        images,
        row["added"],
        row["changed"],
        row["renamed"],
        row["removed"],
        row["touched"],
        matched,
        row["calibration"],
        wall,
    )


def _link_cache(link: Path, cache: Path) -> None:
    """Make ``link`` (a folder of the run) a symlink to the shared ``cache`` folder."""
    cache = cache.resolve()
    cache.mkdir(parents=True, exist_ok=True)
    if link.is_symlink():
        if link.resolve() == cache:
            return
        link.unlink()
    elif link.exists():
        log.info("%s already holds results; not replacing it with the cache %s", link, cache)
        return
    link.symlink_to(cache, target_is_directory=True)
    log.info("%s -> shared cache %s", link, cache)


def _select(only: str | None, until: str | None, cfg: BuildConfig) -> list[str]:
    if only:
        return [only]
    names = STAGE_NAMES[: STAGE_NAMES.index(until) + 1] if until else list(STAGE_NAMES)
    if "export" in names and (not cfg.export.enabled or not cfg.verify.enabled):
        names.remove("export")
    if "bridge" in names and cfg.retrieval.bridge_k == 0:  # off: the build is the one without the stage
        names.remove("bridge")
    return names


def print_summary(run: RunLayout) -> None:
    """What the build wrote, and the graph stats."""
    print(f"map written to {run.root}")
    for label, path in [
        ("images", run.images),
        ("descriptors", run.descriptors),
        ("calibration", run.calibration),
        ("candidates", run.candidates),
        ("verified", run.verified),
        ("bridge", run.bridge),
        ("edges", run.edges),
        ("colmap db", run.colmap_db),
    ]:
        if path.exists():
            print(f"  {label:12s} {path}")
    if run.calibration.is_file():
        c = read_json(run.calibration)
        print(
            f"  calibration  tau={c.get('tau'):.1f} d_vpr={c.get('d_vpr'):.3f} "
            f"({'fallback' if c.get('fallback_used') else 'calibrated'})"
        )
    if run.graph_stats.is_file():
        s = read_json(run.graph_stats)
        s.pop("_meta", None)
        keys = ["vertices", "edges", "msf_edges", "loop_edges", "components", "largest_component", "mean_degree"]
        keys += ["avg_shortest_path", "diameter"]
        print("  graph        " + json.dumps({k: s[k] for k in keys if k in s}))
