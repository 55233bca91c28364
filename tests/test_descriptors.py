"""Global descriptors: VLAD helpers, the descriptors stage, QueryEncoder, CNN and checkpoint encoders."""

from __future__ import annotations

import hashlib
import itertools
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from skimage import data

from pipeline import artifacts
from pipeline.config import BuildConfig, DescriptorsConfig, FeaturesConfig, to_dict
from pipeline.errors import UserError
from pipeline.mapping.descriptors import QueryEncoder, encode_collection, l2_normalise, main, vlad
from pipeline.mapping.descriptors.checkpoint import load_checkpoint, save_checkpoint
from pipeline.mapping.descriptors.cnn import GlobalNet, NetEncoder
from pipeline.mapping.descriptors.vlad import Vocabulary, fit_vocabulary, sample_indices
from pipeline.mapping.features import load_image
from pipeline.mapping.features import main as features_main

torch.set_num_threads(1)
SIZE = 160


def views() -> list[np.ndarray]:
    """Two overlapping crops of one photo (0, 1), a farther crop (2) and unrelated photos (3, 4)."""
    a = data.astronaut()
    crops = [
        a[0:320, 0:320],
        a[60:380, 80:400],
        a[192:512, 192:512],
        data.chelsea()[:, :320],
        data.coffee()[:, 100:420],
    ]
    return [np.asarray(Image.fromarray(c).resize((SIZE, SIZE), Image.Resampling.BILINEAR)) for c in crops]


def small_cfg(**descriptors: object) -> BuildConfig:
    return BuildConfig(
        features=FeaturesConfig(max_keypoints=256, resize_long_side=SIZE),
        descriptors=DescriptorsConfig(**{"vocabulary_size": 8, **descriptors}),
    )


def make_run(root: Path, images: dict[str, np.ndarray], cfg: BuildConfig) -> artifacts.RunLayout:
    """RUN with images.parquet (duplicates marked) and run.json, as ingest/build write them."""
    rows: dict[str, list] = {k: [] for k in artifacts.TABLES["images"].names}
    first: dict[str, int] = {}
    for i, (name, rgb) in enumerate(sorted(images.items())):
        path = root / "images" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists():
            Image.fromarray(rgb).save(path)
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        values = [i, name, sha, rgb.shape[1], rgb.shape[0], "ok", None, first.get(sha)]
        for key, value in zip(artifacts.TABLES["images"].names, values):
            rows[key].append(value)
        first.setdefault(sha, i)
    run = artifacts.RunLayout(root / "run")
    run.root.mkdir(parents=True, exist_ok=True)
    artifacts.write_table(run.images, "images", rows, input_fingerprint=str(sorted(images)))
    artifacts.write_json(run.run_json, {"images_root": str(root / "images"), "config": to_dict(cfg)})
    return run


def read_descriptors(run: artifacts.RunLayout) -> tuple[np.ndarray, np.ndarray]:
    table = artifacts.read_table(run.descriptors, "descriptors")
    ids = table.column("image_id").to_numpy()
    desc = np.stack(table.column("descriptor").to_numpy(zero_copy_only=False)).astype(np.float32)
    return ids, desc


def test_helpers_are_unit_norm_and_zero_safe() -> None:
    rng = np.random.default_rng(0)
    x = l2_normalise(rng.normal(size=(5, 16)))
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, rtol=1e-5)
    assert np.all(l2_normalise(np.zeros((2, 4))) == 0)
    centroids = l2_normalise(rng.normal(size=(4, 16)))
    v = vlad(rng.normal(size=(30, 16)), centroids)
    assert v.shape == (64,) and abs(np.linalg.norm(v) - 1.0) < 1e-5
    assert np.all(vlad(np.zeros((0, 16)), centroids) == 0)
    picks = sample_indices([5, 0, 7], max_points=6, seed=1)
    assert sum(len(p) for p in picks) == 6 and all(np.all(p < c) for p, c in zip(picks, [5, 1, 7]))
    assert all(np.array_equal(a, b) for a, b in zip(picks, sample_indices([5, 0, 7], 6, 1)))
    voc = Vocabulary(centroids=centroids, key="k", info={})
    assert np.allclose(voc.encode(np.zeros((0, 16))), 1.0 / 8.0)  # fixed unit fallback for M = 0


def test_vocabulary_is_deterministic() -> None:
    points = np.random.default_rng(3).normal(size=(400, 32)).astype(np.float32)
    a = fit_vocabulary(points, 8, 10, seed=0)
    b = fit_vocabulary(points.copy(), 8, 10, seed=0)
    assert a.shape == (8, 32) and np.array_equal(a, b)
    with pytest.raises(UserError, match="vocabulary_size"):
        fit_vocabulary(points[:4], 8, 10, seed=0)


def test_vlad_puts_overlapping_views_closest() -> None:
    desc, vocabulary = encode_collection(small_cfg(), views())
    assert vocabulary is not None and desc.shape == (5, 8 * 128)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    dist = {(i, j): float(np.linalg.norm(desc[i] - desc[j])) for i, j in itertools.combinations(range(5), 2)}
    assert dist[0, 1] == min(dist.values()), dist
    assert dist[0, 1] < dist[0, 3] and dist[0, 1] < dist[0, 4]


def test_descriptors_stage_query_encoder_and_growth(tmp_path: Path) -> None:
    cfg = small_cfg()
    imgs = views()
    names = {
        "a.png": imgs[0],
        "b.png": imgs[1],
        "c.png": imgs[3],
        "dup.png": imgs[0],
        "flat.png": np.full((90, 120, 3), 60, np.uint8),
    }
    run = make_run(tmp_path, names, cfg)
    features_main(cfg, run)
    out = main(cfg, run)
    assert out == run.descriptors and run.vocabulary.is_file() and run.vocabulary.with_suffix(".json").is_file()
    ids, desc = read_descriptors(run)
    assert ids.tolist() == [0, 1, 2, 3, 4] and desc.shape == (5, 8 * 128)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    assert np.array_equal(desc[0], desc[3])  # dup.png duplicates a.png
    meta = artifacts.read_meta(run.descriptors)
    assert meta["extra"]["empty_images"] == 1 and meta["extra"]["dim"] == 8 * 128

    # the query encoder describes a map image exactly like the stage did
    enc = QueryEncoder(run)
    assert enc.dim == 8 * 128
    rgb, _ = load_image(tmp_path / "images" / "b.png", 0)
    np.testing.assert_allclose(enc.encode(rgb), desc[1], atol=1e-5)
    assert enc.encode_many([rgb, rgb]).shape == (2, 8 * 128)

    # fresh: a second call writes nothing
    mtime = run.descriptors.stat().st_mtime_ns
    main(cfg, run)
    assert run.descriptors.stat().st_mtime_ns == mtime

    # the collection grows: the vocabulary is reused, old descriptors do not change
    vocab_bytes = run.vocabulary.read_bytes()
    names["e.png"] = imgs[4]
    run = make_run(tmp_path, names, cfg)
    features_main(cfg, run)
    main(cfg, run)
    assert run.vocabulary.read_bytes() == vocab_bytes
    ids2, desc2 = read_descriptors(run)
    assert len(ids2) == 6 and np.array_equal(desc2[:4], desc[:4])

    # a vocabulary setting changes: refit
    cfg9 = small_cfg(vocabulary_size=9)
    main(cfg9, run)
    assert read_descriptors(run)[1].shape == (6, 9 * 128)


def test_pca_whitening(tmp_path: Path) -> None:
    cfg = small_cfg(pca_dim=3)
    desc, vocabulary = encode_collection(cfg, views())
    assert desc.shape == (5, 3) and vocabulary is not None and vocabulary.pca is not None
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    vocabulary.save(tmp_path / "vocabulary.npy")
    again = Vocabulary.load(tmp_path / "vocabulary.npy", vocabulary.key)
    assert again is not None and again.dim == 3
    assert Vocabulary.load(tmp_path / "vocabulary.npy", "another-key") is None
    with pytest.raises(UserError, match="pca_dim"):
        encode_collection(small_cfg(pca_dim=10), views())


@pytest.mark.parametrize(("arch", "extra"), [("resnet-gem", {}), ("netvlad", {"num_clusters": 4})])
def test_checkpoint_round_trip(tmp_path: Path, arch: str, extra: dict) -> None:
    torch.manual_seed(0)
    model = GlobalNet("resnet18", "gem" if arch == "resnet-gem" else "netvlad", dim=32, **extra)
    path = save_checkpoint(tmp_path / "vpr.pt", model, arch=arch, backbone="resnet18", image_size=64, **extra)
    loaded, meta = load_checkpoint(path)
    assert meta["dim"] == 32 and meta["image_size"] == 64 and loaded.out_dim == 32
    enc = NetEncoder(loaded, meta["image_size"])
    y = enc.encode(views()[0])
    assert y.shape == (32,) and abs(np.linalg.norm(y) - 1.0) < 1e-5
    np.testing.assert_allclose(y, NetEncoder(model, 64).encode(views()[0]), atol=1e-5)


def test_bad_checkpoints_are_user_errors(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a checkpoint at all")
    with pytest.raises(UserError, match=r"garbage\.pt"):
        load_checkpoint(garbage)
    with pytest.raises(UserError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    pickled = tmp_path / "code.pt"
    with open(pickled, "wb") as fh:  # an arbitrary pickled object is refused by weights_only loading
        pickle.dump({"arch": "resnet-gem", "obj": Path("x")}, fh, protocol=2)
    with pytest.raises(UserError, match="weights-only"):
        load_checkpoint(pickled)
    no_dim = tmp_path / "no_dim.pt"
    torch.save({"arch": "resnet-gem", "state_dict": {}, "image_size": 64}, no_dim)
    with pytest.raises(UserError, match="'dim'"):
        load_checkpoint(no_dim)
    wrong = tmp_path / "wrong.pt"
    torch.save(
        {"arch": "resnet-gem", "backbone": "resnet18", "dim": 8, "image_size": 64, "state_dict": {"x": torch.zeros(1)}},
        wrong,
    )
    with pytest.raises(UserError, match="do not fit"):
        load_checkpoint(wrong)
    dino = tmp_path / "dino.pt"
    torch.save({"arch": "dinov2-salad", "dim": 8, "image_size": 64, "state_dict": {}}, dino)
    with pytest.raises(UserError, match="unsupported arch"):
        load_checkpoint(dino)


def test_cnn_gem_encoder_runs_offline() -> None:
    cfg = BuildConfig(descriptors=DescriptorsConfig(encoder="cnn-gem", image_size=64))
    desc, vocabulary = encode_collection(cfg, views()[:2])
    assert vocabulary is None and desc.shape == (2, 512)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)


def test_descriptors_stage_with_a_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(1)
    ckpt = save_checkpoint(
        tmp_path / "vpr.pt", GlobalNet("resnet18", "gem", dim=16), arch="resnet-gem", backbone="resnet18", image_size=64
    )
    cfg = BuildConfig(descriptors=DescriptorsConfig(encoder="checkpoint", checkpoint=str(ckpt)))
    imgs = views()
    run = make_run(tmp_path, {"a.png": imgs[0], "b.png": imgs[3], "dup.png": imgs[0]}, cfg)
    main(cfg, run)  # network encoders read the images themselves: no features stage needed
    ids, desc = read_descriptors(run)
    assert ids.tolist() == [0, 1, 2] and desc.shape == (3, 16) and np.array_equal(desc[0], desc[2])
    rgb, _ = load_image(tmp_path / "images" / "b.png", 0)
    np.testing.assert_allclose(QueryEncoder(run.root).encode(rgb), desc[1], atol=1e-5)
