import cv2
import numpy as np
import pytest

from common.preprocess import add_pixel_noise, area_weights, preprocess, resize_area


def test_area_weights_rows_are_averages() -> None:
    w = area_weights(120, 85)
    assert w.shape == (85, 120)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    # Output pixel 0 covers source [0, 1.41): all of pixel 0 and 0.41 of pixel 1.
    assert w[0, 0] == pytest.approx(85 / 120)
    assert w[0, 1] == pytest.approx((120 / 85 - 1) * 85 / 120, rel=1e-5)


def test_resize_matches_opencv_inter_area() -> None:
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, size=(120, 160), dtype=np.uint8)
    ours = resize_area(frame, 85).astype(int)
    ref = cv2.resize(frame, (85, 85), interpolation=cv2.INTER_AREA).astype(int)
    assert ours.shape == (85, 85)
    assert np.abs(ours - ref).max() <= 1


def test_constant_frame_stays_constant() -> None:
    assert np.all(resize_area(np.full((240, 320), 77, np.uint8), 85) == 77)


def test_noise_has_the_requested_sigma_and_is_clipped() -> None:
    rng = np.random.default_rng(2)
    frame = np.full((120, 160), 128, np.uint8)
    noisy = add_pixel_noise(frame, 50.0, rng)
    assert noisy.dtype == np.uint8
    assert noisy.astype(float).std() == pytest.approx(50.0, rel=0.03)
    assert add_pixel_noise(np.zeros((4, 4), np.uint8), 50.0, rng).min() >= 0
    assert add_pixel_noise(frame, 0.0, rng) is frame


def test_noise_needs_a_generator() -> None:
    with pytest.raises(ValueError, match="Generator"):
        preprocess(np.zeros((120, 160), np.uint8), 85, sigma=5.0)
