"""Snakemake: lint, dry run, and a real end-to-end run on the tiny demo config, equal to `build`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.artifacts import read_json, read_meta, read_table
from pipeline.report import timings

ROOT = Path(__file__).resolve().parent.parent
SNAKEMAKE = str(Path(sys.executable).parent / "snakemake")
DEMO = ROOT / "workflows" / "config" / "demo.yaml"


def _snakemake(workdir: Path, *args: str, timeout: int = 1200, config: Path = DEMO) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SNAKEMAKE, "-s", str(ROOT / "Snakefile"), "--configfile", str(config), "--directory", str(workdir), *args],
        cwd=workdir,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_snakemake_lint(tmp_path):
    res = _snakemake(tmp_path, "--lint")
    assert res.returncode == 0, res.stdout + res.stderr


def test_dry_run_plans_every_stage(tmp_path):
    res = _snakemake(tmp_path, "-n", "--quiet", "rules")
    assert res.returncode == 0, res.stdout + res.stderr
    for rule in ("simulate", "map_ingest", "map_describe", "map_calibrate", "map_retrieve", "map_verify"):
        assert rule in res.stdout, rule
    assert "map_prune" in res.stdout and "evaluate" in res.stdout


def test_invalid_config_is_rejected_by_the_schema(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("worlds: [garage-1]\n")
    res = _snakemake(tmp_path, "-n", timeout=300, config=bad)
    assert res.returncode != 0 and "garage-1" in (res.stdout + res.stderr)


def test_method_variants_and_posed_collections_are_planned(tmp_path):
    cfg = tmp_path / "variants.yaml"
    cfg.write_text(
        "datadir: data/v\nworlds: [home-0]\nmethods:\n  ravel: fast\n"
        "  k-5: {preset: fast, set: {graph.kmeans_k: 5, calibration.cluster_space: linear}}\n"
        "replay_maps: [clean/k-5]\nconditions: [clean, noise]\nnoise_worlds: [home-1]\n"
        "localize_conditions: [clean, rotation]\nlocalize_methods: [bpl, seq]\nlocalize_perturbed_methods: [vpr]\n"
        "replay_streams: [stream, path, view]\npaths: {paths: 2, nodes: 7}\n"
        "posed_collections:\n  cam: {kind: csv, source: poses.csv, images: photos}\n"
    )
    res = _snakemake(tmp_path, "-n", "-p", timeout=300, config=cfg)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert '--set build.calibration.cluster_space="linear" --set build.graph.kmeans_k=5' in out
    assert "--out data/v/runs/home-0/clean/k-5 --force" in out  # the workflow owns its run directories
    assert "data/v/runs/home-0/clean/k-5/localization/stream00__clean__bpl.parquet" in out
    assert "data/v/runs/home-0/clean/ravel/localization" not in out  # replay_maps picks the maps
    assert "stream00__clean__seq.parquet" in out and "stream00__rotation__vpr.parquet" in out
    assert "stream00__rotation__bpl" not in out  # perturbed streams: localize_perturbed_methods only
    assert "runs/home-0/noise" not in out  # +noise only on noise_worlds
    assert f"paths data/v/worlds/home-0 --config {cfg}" in out  # node paths of the world, then replayed
    assert "path01__clean__bpl.parquet" in out and "path01__rotation__vpr.parquet" in out
    assert "path02__" not in out
    assert "view01__clean__bpl.parquet" in out and "view01__rotation__vpr.parquet" in out  # map-view twins
    assert "posegt csv poses.csv --out data/v/real/cam --images photos" in out
    assert "data/v/real-runs/cam/k-5/evaluation.json" in out
    bad = tmp_path / "bad.yaml"
    bad.write_text("methods:\n  x: {preset: fast, set: {kmeans_k: 5}}\n")  # not section.field
    res = _snakemake(tmp_path, "-n", timeout=300, config=bad)
    assert res.returncode != 0


def _localize_jobs(out: str) -> dict[str, tuple[int, list[str]]]:
    """Dry-run output -> {output name: (threads, names of the replays it waits for)} of the localize jobs."""
    jobs = {}
    for block in out.split("rule localize:\n")[1:]:
        lines = []
        for line in block.splitlines():
            if not line.startswith("    "):
                break
            lines.append(line.strip().split(": ", 1))
        fields = dict(kv for kv in lines if len(kv) == 2)
        waits = [Path(f).name for f in fields["input"].split(", ") if "/localization/" in f]
        jobs[Path(fields["output"]).name] = (int(fields.get("threads", 1)), waits)
    return jobs


def _planned_localize_jobs(tmp_path: Path, extra: str) -> dict[str, tuple[int, list[str]]]:
    """The localize jobs (:func:`_localize_jobs`) of a dry run on one small world, one continuous
    stream, with the config lines ``extra`` added."""
    cfg = tmp_path / "replay.yaml"
    cfg.write_text("datadir: data/e\nworlds: [home-0]\nmethods:\n  ravel: fast\nsim: {streams: 1}\n" + extra)
    res = _snakemake(tmp_path, "-n", "--cores", "2", timeout=300, config=cfg)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    return _localize_jobs(out)


def test_each_query_scale_is_encoded_by_one_two_core_replay(tmp_path):
    """The first method (config order) that needs a stream's query scale encodes it with both
    cores; every other replay of the stream + condition waits for the encoders and runs on one."""
    jobs = _planned_localize_jobs(
        tmp_path,
        "localize_conditions: [clean, rotation]\n"
        "localize_methods: [bpl, vpr-pyr2, seq, bpl-pyr2]\nlocalize_perturbed_methods: [vpr, bpl-pyr2]\n",
    )
    assert jobs == {
        "stream00__clean__bpl.parquet": (2, []),
        "stream00__clean__vpr-pyr2.parquet": (2, ["stream00__clean__bpl.parquet"]),  # encodes scale 2^-1/2
        "stream00__clean__seq.parquet": (1, ["stream00__clean__bpl.parquet"]),
        "stream00__clean__bpl-pyr2.parquet": (1, ["stream00__clean__bpl.parquet", "stream00__clean__vpr-pyr2.parquet"]),
        "stream00__rotation__vpr.parquet": (2, []),
        "stream00__rotation__bpl-pyr2.parquet": (2, ["stream00__rotation__vpr.parquet"]),
    }


def test_verified_replays_wait_for_one_verifier_guided_first(tmp_path):
    """The verified methods of a stream + condition share one cache of inlier counts: the guided
    method (listed last here) computes it with both cores, first of all, and encodes the queries;
    the other verified methods wait for it instead of computing the same counts beside it."""
    jobs = _planned_localize_jobs(tmp_path, "localize_methods: [bpl, bpl-verify, vpr-verify, bpl-verify-guided]\n")
    lead = "stream00__clean__bpl-verify-guided.parquet"
    assert jobs == {
        lead: (2, []),
        "stream00__clean__bpl.parquet": (1, [lead]),
        "stream00__clean__bpl-verify.parquet": (1, [lead]),
        "stream00__clean__vpr-verify.parquet": (1, [lead]),
    }


def test_localize_jobs_stream_replays_every_method_of_a_stream_in_one_job(tmp_path):
    """localize_jobs = stream: one two-core job per stream + query condition, its outputs the
    condition's methods, one `pipeline localize --method a,b,...` with a {method} output name."""
    cfg = tmp_path / "grouped.yaml"
    cfg.write_text(
        "datadir: data/g\nworlds: [home-0]\nmethods:\n  ravel: fast\nsim: {streams: 1}\nlocalize_jobs: stream\n"
        "replay_streams: [stream, path]\npaths: {paths: 1, nodes: 5}\nlocalize_conditions: [clean, rotation]\n"
        "localize_methods: [bpl, vpr-pyr2, seq]\nlocalize_perturbed_methods: [vpr, bpl-pyr2]\n"
    )
    res = _snakemake(tmp_path, "-n", "-p", "--cores", "2", "localization_report", timeout=300, config=cfg)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert "rule localize:" not in out
    jobs = {}
    for rule in ("localize_clean", "localize_perturbed"):
        for block in out.split(f"rule {rule}:\n")[1:]:
            fields = dict(line.strip().split(": ", 1) for line in block.split("\n\n")[0].splitlines() if ": " in line)
            jobs[fields["log"].rsplit("/", 1)[1]] = (
                rule,
                int(fields["threads"]),
                sorted(Path(f).name for f in fields["output"].split(", ")),
            )
    assert jobs == {
        "localize-stream00-clean.log": (
            "localize_clean",
            2,
            ["stream00__clean__bpl.parquet", "stream00__clean__seq.parquet", "stream00__clean__vpr-pyr2.parquet"],
        ),
        "localize-path00-clean.log": (
            "localize_clean",
            2,
            ["path00__clean__bpl.parquet", "path00__clean__seq.parquet", "path00__clean__vpr-pyr2.parquet"],
        ),
        "localize-stream00-rotation.log": (
            "localize_perturbed",
            2,
            ["stream00__rotation__bpl-pyr2.parquet", "stream00__rotation__vpr.parquet"],
        ),
        "localize-path00-rotation.log": (
            "localize_perturbed",
            2,
            ["path00__rotation__bpl-pyr2.parquet", "path00__rotation__vpr.parquet"],
        ),
    }
    run = "data/g/runs/home-0/clean/ravel"
    assert (
        f"--condition 'rotation' --method vpr,bpl-pyr2 --config {cfg} "
        f"--output '{run}/localization/stream00__rotation__{{method}}.parquet'"
    ) in out


def test_report_rules_pass_the_configured_summary(tmp_path):
    base = "datadir: data/s\nworlds: [home-0]\nreplay_streams: [path]\npaths: {paths: 1, nodes: 5}\n"
    cfg = tmp_path / "summary.yaml"
    cfg.write_text(base + "report_summary: notes/how it ran.md\nlocalization_summary: notes/loc.md\n")
    res = _snakemake(tmp_path, "-n", "-p", "paper", "localization_report", timeout=300, config=cfg)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert "--summary 'notes/how it ran.md' --workflow-config " in out and "--title 'Mapping benchmark (paper)'" in out
    assert "--localization --out-root reports/localization --summary notes/loc.md --workflow-config " in out
    plain = tmp_path / "plain.yaml"
    plain.write_text(base)
    res = _snakemake(tmp_path, "-n", "-p", "paper", "localization_report", timeout=300, config=plain)
    assert res.returncode == 0 and "--summary" not in res.stdout + res.stderr


@pytest.mark.slow
@pytest.mark.timeout(2400)  # a full workflow run plus a build: ~3 min idle, 15+ min on a loaded 2-core VM
def test_real_run_matches_build(tmp_path):
    res = _snakemake(tmp_path, "--cores", "2")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    run = tmp_path / "data" / "snakemake-demo" / "runs" / "home-0" / "clean" / "ravel"
    world = tmp_path / "data" / "snakemake-demo" / "worlds" / "home-0"
    for name in ("images.parquet", "descriptors.parquet", "calibration.json", "candidates.parquet"):
        assert (run / name).is_file(), name
    for name in ("verified.parquet", "edges.parquet", "graph_stats.json", "metrics.parquet", "evaluation.json"):
        assert (run / name).is_file(), name
    assert (run / "logs" / "verify.log").is_file()
    stats = read_json(run / "graph_stats.json")
    assert stats["vertices"] > 10 and stats["edges"] > 0
    # the same config through `build` gives the same map
    other = tmp_path / "build-run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "--quiet",
            "build",
            str(world),
            "--out",
            str(other),
            "--preset",
            "fast",
            "--config",
            str(DEMO),
        ],
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The same stages and config give the same artifacts: Snakemake sets OMP_NUM_THREADS per job,
    # but feature extraction and k-means pin their thread count (pipeline.mapping.features.extract), so the
    # features, descriptors, calibration and map are identical to a plain `build`'s.
    for name in ("images.parquet", "descriptors.parquet", "candidates.parquet", "verified.parquet", "edges.parquet"):
        assert read_meta(run / name)["content"] == read_meta(other / name)["content"], (name, _where_differ(run, other))
    for name in ("calibration.json", "graph_stats.json"):
        a, b = read_json(run / name), read_json(other / name)
        for d in (a, b):
            d.pop("_meta", None), d.pop("seconds", None)  # provenance and wall time
        assert a == b, name
    ea, eb = pq.read_table(run / "edges.parquet").to_pandas(), pq.read_table(other / "edges.parquet").to_pandas()
    assert ea.equals(eb)
    assert (run / "localization" / "stream00__clean__bpl.parquet").is_file()
    _check_duckdb(run)
    _check_timings(tmp_path, run)


def _check_duckdb(run: Path) -> None:
    """The tables of a real run read in DuckDB as a data engineer would (README, docs/schemas.md):
    the same rows and numbers as pyarrow and the run's JSON, the provenance metadata readable in SQL."""
    import duckdb

    con = duckdb.connect()
    edges, images = run / "edges.parquet", run / "images.parquet"
    loc = run / "localization" / "stream00__clean__bpl.parquet"
    # the README's query
    by_kind = dict(con.execute(f"SELECT kind, count(*) FROM '{edges}' GROUP BY kind").fetchall())
    assert by_kind == pq.read_table(edges).to_pandas()["kind"].value_counts().to_dict()
    # every edge joins two accepted images on image_id
    joined = con.execute(
        f"SELECT count(*) FROM '{edges}' e JOIN '{images}' a ON e.i = a.image_id JOIN '{images}' b "
        f"ON e.j = b.image_id WHERE a.status = 'ok' AND b.status = 'ok' AND e.i < e.j"
    ).fetchone()[0]
    assert joined == sum(by_kind.values()) > 0
    # the provenance key, as docs/schemas.md spells the query
    meta = con.execute(
        f"SELECT decode(value) FROM parquet_kv_metadata('{edges}') WHERE decode(key) = 'ulvn'"
    ).fetchone()[0]
    assert json.loads(meta) == read_meta(edges)
    # metrics and localization accuracy in SQL equal the JSON summaries
    f1 = con.execute(f"SELECT f1 FROM '{run / 'metrics.parquet'}' WHERE level = 'node'").fetchone()[0]
    assert f1 == pytest.approx(read_json(run / "evaluation.json")["node"]["f1"])
    acc = con.execute(f"SELECT avg(correct::INT) FROM '{loc}'").fetchone()[0]
    assert acc == pytest.approx(read_json(loc.with_suffix(".json"))["accuracy"])
    # vector columns are fixed-size lists: one row per image, the map's dimension
    desc = run / "descriptors.parquet"
    dims = con.execute(f"SELECT DISTINCT len(descriptor) FROM '{desc}'").fetchall()
    size = pq.read_schema(desc).field("descriptor").type.list_size
    assert dims == [(size,)] and size > 0
    rows = con.execute(f"SELECT count(*) FROM '{desc}' d JOIN '{images}' a USING (image_id)").fetchone()[0]
    assert rows == pq.read_metadata(desc).num_rows > 0


def _where_differ(run: Path, other: Path) -> str:
    """Which inputs of two runs' descriptors differ: local features, VLAD vocabulary, descriptor rows.

    For the failure message of test_real_run_matches_build (once seen differing in a fresh clone
    and not reproduced since): says where the first difference enters.
    """
    out = []
    roots = [(r / "features").resolve() for r in (run, other)]
    feats = sorted(p.relative_to(roots[0]) for p in roots[0].rglob("*.npz") if "vlad" not in p.parts)
    differ = []
    for f in feats:
        if not (roots[1] / f).is_file():
            differ.append(f)
            continue
        a, b = np.load(roots[0] / f), np.load(roots[1] / f)
        if any(not np.array_equal(a[k], b[k]) for k in a.files):
            differ.append(f)
    out.append(f"features: {len(differ)} of {len(feats)} files differ {[str(f) for f in differ[:3]]}")
    va, vb = (np.load(r / "vocabulary.npy") for r in (run, other))
    out.append(f"vocabulary equal: {np.array_equal(va, vb)} (max |diff| {np.abs(va - vb).max():.3g})")
    da, db = (
        np.stack(
            read_table(r / "descriptors.parquet", "descriptors").column("descriptor").to_numpy(zero_copy_only=False)
        )
        for r in (run, other)
    )
    rows = np.flatnonzero((da != db).any(axis=1))
    out.append(f"descriptor rows differing: {rows.size} of {len(da)} (max |diff| {np.abs(da - db).max():.3g})")
    return "; ".join(out)


def _check_timings(workdir, run):
    """`pipeline timings` on the real run: one row per job (not per output), every stage rule there."""
    text = timings.main(workdir, out_dir=workdir / "timings", title="Demo workflow")
    jobs = read_table(workdir / "timings" / "workflow_jobs.parquet", "workflow_jobs").to_pandas()
    assert (workdir / "timings" / "timings.md").read_text() == text
    stages = ("map_ingest", "map_describe", "map_calibrate", "map_retrieve", "map_verify", "map_prune", "evaluate")
    for rule in ("simulate", "shared_features", *stages):
        assert rule in set(jobs["rule"]), rule
        assert f"| {rule} |" in text, rule
    # simulate writes several files but is one job; the map stages run once per run directory
    assert (jobs["rule"] == "simulate").sum() == 1
    assert (jobs["rule"] == "map_calibrate").sum() == 1
    calib = jobs[jobs["rule"] == "map_calibrate"].iloc[0]
    assert calib["output"] in {
        str(p.relative_to(workdir)) for p in (run / "calibration.json", run / "calibration_samples.parquet")
    }
    assert (jobs["seconds"] >= 0).all() and (jobs["end_unix_s"] >= jobs["start_unix_s"]).all()
    assert not jobs["incomplete"].any()
    assert jobs["start_unix_s"].is_monotonic_increasing


def test_one_job_per_map_gives_the_same_maps(tmp_path):
    """map_jobs: run — one `map_build` job per map instead of one per stage; followers wait for
    the lead map of their world and condition; the maps equal a plain `build`'s."""
    cfg = tmp_path / "run-mode.yaml"
    cfg.write_text(
        DEMO.read_text().replace("datadir: data/snakemake-demo", "datadir: data/run-mode")
        + "map_jobs: run\nconditions: [clean, noise]\nnoise_methods: [ravel]\n"
    )
    cfg.write_text(cfg.read_text().replace("methods:\n  ravel: fast\n", "methods:\n  ravel: fast\n  top2: fast+top2\n"))
    res = _snakemake(tmp_path, "--cores", "2", "paper", config=cfg)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    jobs = read_table(_timings_table(tmp_path), "workflow_jobs").to_pandas()
    assert (jobs["rule"] == "map_build").sum() == 3  # clean ravel, clean top2, noise ravel
    assert not jobs["rule"].isin(["map_ingest", "map_verify", "map_prune"]).any()
    build = jobs[jobs["rule"] == "map_build"].set_index("output")
    lead, follower = (build.filter(like=f"clean/{m}/", axis=0).iloc[0] for m in ("ravel", "top2"))
    assert follower["start_unix_s"] >= lead["end_unix_s"] - 1e-6  # the follower waited for the lead
    data = tmp_path / "data" / "run-mode"
    run = data / "runs" / "home-0" / "clean" / "top2"
    assert (run / "evaluation.json").is_file() and (run / "logs" / "build.log").is_file()
    other = tmp_path / "build-top2"
    world, cache = data / "worlds" / "home-0", data / "cache" / "home-0-clean" / "features"
    cmd = ["build", str(world), "--out", str(other), "--preset", "fast+top2", "--config", str(cfg)]
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "--quiet", *cmd, "--feature-cache", str(cache)],
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("descriptors.parquet", "candidates.parquet", "verified.parquet", "edges.parquet"):
        assert read_meta(run / name)["content"] == read_meta(other / name)["content"], name


def _timings_table(workdir):
    timings.main(workdir, out_dir=workdir / "timings")
    return workdir / "timings" / "workflow_jobs.parquet"
