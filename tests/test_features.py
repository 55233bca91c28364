"""Local features: extractors, pixel conventions, image loading, and the cached ``features`` stage."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from skimage import data

from pipeline import artifacts
from pipeline.config import BuildConfig, FeaturesConfig, to_dict
from pipeline.mapping.features import FeatureStore, LocalFeatures, features_hash, load_image, main
from pipeline.mapping.features import extract as extract_mod
from pipeline.mapping.features.extract import extract, extract_image

torch.set_num_threads(1)


def textured(size: int = 256) -> np.ndarray:
    """Astronaut photo, ``size x size x 3`` uint8."""
    img = Image.fromarray(data.astronaut())
    return np.asarray(img.resize((size, size), Image.Resampling.BILINEAR))


def small_cfg(extractor: str = "aliked", **kw: object) -> FeaturesConfig:
    return FeaturesConfig(extractor=extractor, max_keypoints=256, resize_long_side=256, **kw)


def save(path: Path, rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(path)
    return path


@pytest.mark.parametrize("extractor", ["aliked", "disk", "sift"])
def test_extractor_keypoints_scale_with_the_original_image(tmp_path: Path, extractor: str) -> None:
    rgb = textured(256)
    small = save(tmp_path / "small.png", rgb)
    big = save(tmp_path / "big.png", np.asarray(Image.fromarray(rgb).resize((512, 512), Image.Resampling.BICUBIC)))
    cfg = small_cfg(extractor)
    a = extract_image(cfg, small)
    b = extract_image(cfg, big)
    assert len(a) > 100 and len(b) > 100
    assert a.descriptors.shape == (len(a), 128) and a.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a.descriptors, axis=1), 1.0, atol=1e-4)
    assert a.image_size == (256, 256) and b.image_size == (512, 512) and b.feature_size == (256, 256)
    assert np.all(b.keypoints >= 0) and np.all(b.keypoints <= 512)
    # the big image is seen at 256 px too: its keypoints (original px) are those of the small one x 2
    dist = np.linalg.norm(b.keypoints[:, None, :] - 2.0 * a.keypoints[None, :, :], axis=2).min(axis=1)
    assert np.mean(dist < 4.0) > 0.6, np.median(dist)


@pytest.mark.parametrize("extractor", ["aliked", "sift"])
def test_extraction_is_deterministic_and_flat_images_are_empty(extractor: str) -> None:
    cfg = small_cfg(extractor)
    rgb = textured(200)
    k1, s1, d1 = extract(cfg, rgb)
    k2, s2, d2 = extract(cfg, rgb.copy())
    assert np.array_equal(k1, k2) and np.array_equal(s1, s2) and np.array_equal(d1, d2)
    # COLMAP convention: keypoints lie inside [0, W] x [0, H]
    assert k1.min() >= 0.0 and k1.max() <= 200.0
    kf, sf, df = extract(cfg, np.full((120, 160, 3), 128, np.uint8))
    assert kf.shape == (0, 2) and sf.shape == (0,) and df.shape == (0, 128)


def test_load_image_modes_and_exif(tmp_path: Path) -> None:
    rgb = textured(64)[:48]  # 64 wide, 48 high
    grey = Image.fromarray(rgb).convert("L")
    grey.save(tmp_path / "grey.png")
    Image.fromarray(np.asarray(grey).astype(np.uint16) * 257).save(tmp_path / "deep.png")
    Image.fromarray(rgb).convert("RGBA").save(tmp_path / "alpha.png")
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "cmyk.jpg")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise on display
    Image.fromarray(rgb).save(tmp_path / "rotated.jpg", exif=exif.tobytes())

    img, size = load_image(tmp_path / "grey.png", 0)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and size == (64, 48)
    deep, _ = load_image(tmp_path / "deep.png", 0)
    assert np.abs(deep.astype(int) - img.astype(int)).max() <= 1  # 16-bit scaled back to 8 bits
    alpha, _ = load_image(tmp_path / "alpha.png", 32)
    assert alpha.shape == (24, 32, 3)
    cmyk, _ = load_image(tmp_path / "cmyk.jpg", 0)
    assert cmyk.shape == (48, 64, 3)
    rot, size = load_image(tmp_path / "rotated.jpg", 0)
    assert size == (48, 64) and rot.shape == (64, 48, 3)  # EXIF orientation applied
    same, size = load_image(tmp_path / "grey.png", 128)  # never enlarged
    assert same.shape == (48, 64, 3) and size == (64, 48)

    (tmp_path / "broken.jpg").write_bytes(b"not an image")
    from pipeline.errors import UserError

    with pytest.raises(UserError, match=r"broken\.jpg"):
        load_image(tmp_path / "broken.jpg", 0)


def make_run(tmp_path: Path, images: dict[str, np.ndarray], cfg: BuildConfig) -> artifacts.RunLayout:
    """A RUN directory with images.parquet + run.json, as ingest/build would write them."""
    root = tmp_path / "images"
    rows: dict[str, list] = {k: [] for k in artifacts.TABLES["images"].names}
    first: dict[str, int] = {}
    for i, (name, rgb) in enumerate(sorted(images.items())):
        path = save(root / name, rgb)
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        for key, value in [
            ("image_id", i),
            ("path", name),
            ("sha256", sha),
            ("width", rgb.shape[1]),
            ("height", rgb.shape[0]),
            ("status", "ok"),
            ("reason", None),
            ("duplicate_of", first.get(sha)),
        ]:
            rows[key].append(value)
        first.setdefault(sha, i)
    run = artifacts.RunLayout(tmp_path / "run")
    run.root.mkdir(parents=True, exist_ok=True)
    artifacts.write_table(run.images, "images", rows)
    artifacts.write_json(run.run_json, {"images_root": str(root), "config": to_dict(cfg)})
    return run


def test_features_stage_extracts_once_and_stores_empty_images(tmp_path: Path, monkeypatch) -> None:
    rgb = textured(160)
    cfg = BuildConfig(features=FeaturesConfig(max_keypoints=128, resize_long_side=160))
    run = make_run(
        tmp_path,
        {
            "a.png": rgb,
            "b.png": rgb[:, ::-1].copy(),
            "copy_of_a.png": rgb,
            "flat.png": np.full((90, 120, 3), 77, np.uint8),
        },
        cfg,
    )
    calls: list[Path] = []
    real = extract_mod.extract_image

    def spy(c: FeaturesConfig, path: Path):  # type: ignore[no-untyped-def]
        calls.append(Path(path))
        return real(c, path)

    monkeypatch.setattr(extract_mod, "extract_image", spy)
    root = main(cfg, run)
    store = FeatureStore(run.features_dir, features_hash(cfg.features))
    assert root == store.root
    assert sorted(p.name for p in calls) == ["a.png", "b.png", "flat.png"]  # the duplicate is not extracted
    shas = artifacts.read_table(run.images, "images").column("sha256").to_pylist()
    assert all(store.has(s) for s in shas)
    flat = store.read(shas[3])
    assert len(flat) == 0 and flat.descriptors.shape == (0, 128) and flat.image_size == (120, 90)
    assert len(store.read(shas[0])) > 50

    calls.clear()
    main(cfg, run)  # everything cached
    assert calls == []
    # the device does not change the features: same store
    assert features_hash(FeaturesConfig(device="cuda")) == features_hash(FeaturesConfig())
    assert features_hash(FeaturesConfig(max_keypoints=5)) != features_hash(FeaturesConfig())


def test_keypoints_follow_the_colmap_pixel_convention(tmp_path: Path) -> None:
    """Blobs centred on pixel (c, r) are found at (c + 0.5, r + 0.5), also after a 2x downscale."""
    yy, xx = np.mgrid[0:192, 0:256]
    img = np.full((192, 256), 40.0)
    centres = [(100, 60), (180, 130), (50, 150)]
    for cx, cy in centres:
        img += 200.0 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 4.0**2))
    path = save(tmp_path / "blobs.png", np.repeat(img.astype(np.uint8)[..., None], 3, axis=2))
    for long_side in (256, 128):
        feats = extract_image(FeaturesConfig(extractor="sift", max_keypoints=16, resize_long_side=long_side), path)
        for cx, cy in centres:
            err = np.linalg.norm(feats.keypoints - np.array([cx + 0.5, cy + 0.5]), axis=1).min()
            assert err < 0.25, (long_side, cx, cy, err)


def _random_features(rng: np.random.Generator, m: int, dim: int = 128) -> LocalFeatures:
    d = rng.normal(size=(m, dim)).astype(np.float32)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    kp = rng.uniform(0, 640, size=(m, 2)).astype(np.float32)
    return LocalFeatures(kp, rng.uniform(size=m).astype(np.float32), d, (640, 480), (320, 240), "aliked")


def test_packed_store_reads_back_what_was_written(tmp_path: Path) -> None:
    """Packed shards: a batch of writes lands in few files, every image reads back alone (keypoints
    exactly, descriptors to float16 precision), a second store instance finds them, and an image
    with no keypoints keeps its descriptor width."""
    rng = np.random.default_rng(0)
    feats = {f"{k:064x}": _random_features(rng, int(rng.integers(0, 300))) for k in range(23)}
    feats[f"{99:064x}"] = _random_features(rng, 0)
    store = FeatureStore(tmp_path, "cfg", shard_images=10)
    with store.batch():
        for sha, f in feats.items():
            store.write(sha, f)
            assert store.has(sha)  # visible to the writer while its shard is pending
    assert len(store.shards()) == 3  # 24 images in shards of 10, 10 and 4
    other = FeatureStore(tmp_path, "cfg")
    assert other.contents() == sorted(feats)
    for sha, f in feats.items():
        got = other.read(sha)
        np.testing.assert_array_equal(got.keypoints, f.keypoints)
        np.testing.assert_array_equal(got.scores, f.scores)
        assert got.descriptors.dtype == np.float32 and got.descriptors.shape == f.descriptors.shape
        np.testing.assert_allclose(got.descriptors, f.descriptors, atol=1e-3)
        assert (got.image_size, got.feature_size, got.extractor) == ((640, 480), (320, 240), "aliked")
        assert other.num_keypoints(sha) == len(f)
    assert other.read(f"{99:064x}").descriptors.shape == (0, 128)
    assert not other.has("f" * 64)
    with pytest.raises(KeyError):
        other.read("f" * 64)


def test_packed_store_keeps_a_stopped_batch_and_sees_other_writers(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    store = FeatureStore(tmp_path, "cfg", shard_images=100)
    reader = FeatureStore(tmp_path, "cfg")
    assert reader.contents() == []  # the reader's index is now loaded, and empty
    with pytest.raises(RuntimeError), store.batch():
        store.write("a" * 64, _random_features(rng, 5))
        store.write("b" * 64, _random_features(rng, 6))
        raise RuntimeError("extraction stopped")
    assert len(store.shards()) == 1  # what was extracted before the stop is kept
    assert reader.has("b" * 64)  # a miss re-reads the shards another process wrote
    # two writers that both stored an image: it is read from one of them, the same data
    FeatureStore(tmp_path, "cfg").write("a" * 64, _random_features(np.random.default_rng(2), 7))
    assert FeatureStore(tmp_path, "cfg").num_keypoints("a" * 64) in (5, 7)
    assert not list((tmp_path / "cfg" / "shards").glob(".*.tmp"))  # no partial shard left behind


def test_packed_store_misses_reread_the_shards_only_when_they_changed(tmp_path: Path, monkeypatch) -> None:
    """Checking many new images against a large store reads the shards' metadata once, not once per
    image; a shard another process adds afterwards is still found."""
    import os

    rng = np.random.default_rng(3)
    writer = FeatureStore(tmp_path, "cfg")
    writer.write("a" * 64, _random_features(rng, 4))
    shards = writer.shards_dir
    old = shards.stat().st_mtime_ns - 10_000_000_000  # as if written long ago (no coarse-clock doubt)
    os.utime(shards, ns=(old, old))
    reader = FeatureStore(tmp_path, "cfg")
    reads: list[int] = []
    real = FeatureStore._load_index

    def counting(self):  # type: ignore[no-untyped-def]
        reads.append(1)
        return real(self)

    monkeypatch.setattr(FeatureStore, "_load_index", counting)
    assert [reader.has(f"{k:064x}") for k in range(50)] == [False] * 50
    assert reader.has("a" * 64) and len(reads) == 1
    writer.write("b" * 64, _random_features(rng, 5))  # another process adds a shard
    assert reader.has("b" * 64) and len(reads) == 2
