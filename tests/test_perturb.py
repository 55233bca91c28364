"""Perturbations: seeded, uint8 in/out, parameters in range."""

import numpy as np
import pytest

from pipeline.sim.perturb import CONDITIONS, apply_condition, mapping_noise, motion_blur_kernel


def _img() -> np.ndarray:
    from skimage import data

    return np.ascontiguousarray(data.astronaut()[::8, ::8])  # 64 x 64 x 3


def test_mapping_noise_seeded_and_in_range():
    img = _img()
    a = mapping_noise(img, np.random.default_rng(3))
    b = mapping_noise(img, np.random.default_rng(3))
    c = mapping_noise(img, np.random.default_rng(4))
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    # brightness 0.75-1.25, contrast 0.85-1.15 and +-5 % colour keep the mean within ~[0.6, 1.4]
    for s in range(20):
        out = mapping_noise(img, np.random.default_rng(s))
        ratio = out.mean() / img.mean()
        assert 0.6 < ratio < 1.4


def test_motion_blur_kernel():
    for length in (3, 5, 7, 9, 11):
        for angle in (0, 45, 90, 135):
            k = motion_blur_kernel(length, angle)
            assert k.shape == (length, length)
            assert abs(k.sum() - 1.0) < 1e-6
            assert (k > 0).sum() >= length


@pytest.mark.parametrize("cond", CONDITIONS)
def test_conditions_seeded(cond):
    img = _img()
    a = apply_condition(img, cond, np.random.default_rng(1))
    b = apply_condition(img, cond, np.random.default_rng(1))
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert np.array_equal(a, b)
    if cond == "clean":
        assert np.array_equal(a, img)
    else:
        assert not np.array_equal(a, img)


def test_bad_input():
    with pytest.raises(ValueError):
        apply_condition(_img(), "fog", np.random.default_rng(0))
    with pytest.raises(ValueError):
        mapping_noise(np.zeros((4, 4), np.uint8), np.random.default_rng(0))
