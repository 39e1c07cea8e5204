import cv2
import numpy as np
import pytest

from common.config import EnvConfig
from common.env import preprocess as pp
from common.env.preprocess import (
    add_pixel_noise,
    area_weights,
    preprocess,
    resize_area,
    resize_area_exact,
    rgb_to_gray,
    rgb_to_gray_exact,
)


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


def _engine_frames(resolution: str, frame_source: str, steps: int = 150) -> list[np.ndarray]:
    """The engine's frames of ``steps`` random-play steps (RGB24 for the paper's state, else GRAY8)."""
    from common.env.doom import DoomEnv

    env = DoomEnv(EnvConfig(resolution=resolution, frame_source=frame_source), seed=7)
    rng = np.random.default_rng(7)
    frames = []
    try:
        env.reset()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
            assert env.clean_frame is not None
            frames.append(env.clean_frame.copy())
            if terminated or truncated:
                env.reset()
    finally:
        env.close()
    return frames


@pytest.mark.parametrize(("resolution", "frame_source"), [("160x120", "render"), ("160x120", "paper")])
def test_opencv_resize_and_gray_agree_with_the_exact_forms_on_real_frames(
    resolution: str, frame_source: str
) -> None:
    """What the env runs (OpenCV) against the numpy reference, on ViZDoom's frames: the 160x120 GRAY8
    render and the paper's 320x240 RGB24 state (gray, then 85x85)."""
    assert pp.cv2 is not None  # the runtime dependency: the fast path is the one tested
    frames = _engine_frames(resolution, frame_source)
    differing = 0
    for frame in frames:
        if frame.ndim == 3:
            gray = rgb_to_gray(frame)
            assert np.abs(gray.astype(int) - rgb_to_gray_exact(frame)).max() <= 1
            frame = gray
        ours, ref = resize_area(frame, 85).astype(int), resize_area_exact(frame, 85).astype(int)
        assert ours.shape == (85, 85)
        assert np.abs(ours - ref).max() <= 1
        differing += int((ours != ref).sum())
    assert differing <= 0.01 * len(frames) * 85 * 85  # at most 1% of the pixels: a wide margin


def test_opencv_resize_agrees_on_the_320x240_render() -> None:
    frames = _engine_frames("320x240", "render", steps=60)
    for frame in frames:
        assert np.abs(resize_area(frame, 85).astype(int) - resize_area_exact(frame, 85)).max() <= 1


def test_opencv_gray_within_one_level_on_random_colours() -> None:
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8)
    assert np.abs(rgb_to_gray(rgb).astype(int) - rgb_to_gray_exact(rgb)).max() <= 1


def test_numpy_fallback_without_opencv(monkeypatch: pytest.MonkeyPatch) -> None:
    frame = np.random.default_rng(4).integers(0, 256, size=(120, 160), dtype=np.uint8)
    monkeypatch.setattr(pp, "cv2", None)
    assert np.array_equal(resize_area(frame, 85), resize_area_exact(frame, 85))
    rgb = np.random.default_rng(5).integers(0, 256, size=(24, 32, 3), dtype=np.uint8)
    assert np.array_equal(rgb_to_gray(rgb), rgb_to_gray_exact(rgb))


def test_non_uint8_frames_and_enlarging_take_the_exact_form() -> None:
    frame = np.random.default_rng(6).uniform(0, 255, size=(120, 160)).astype(np.float32)
    assert np.array_equal(resize_area(frame, 85), resize_area_exact(frame, 85))
    with pytest.raises(ValueError, match="only shrinks"):
        resize_area(np.zeros((40, 60), np.uint8), 85)
