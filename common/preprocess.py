"""Frame preprocessing: Gaussian pixel noise, then an area-interpolated resize to a square uint8 frame.

Pure numpy so that thin actors need no OpenCV or torch. The resize is two small matrix products with
pixel-area overlap weights, which is what OpenCV's INTER_AREA computes when shrinking.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=16)
def area_weights(src: int, dst: int) -> np.ndarray:
    """[dst, src] matrix: row i averages the source pixels overlapping output pixel i, by overlap."""
    if dst > src:
        raise ValueError(f"area resize only shrinks: {src} -> {dst}")
    scale = src / dst
    w = np.zeros((dst, src), dtype=np.float32)
    for i in range(dst):
        lo, hi = i * scale, (i + 1) * scale
        for j in range(int(np.floor(lo)), min(int(np.ceil(hi)), src)):
            w[i, j] = min(hi, j + 1) - max(lo, j)
    w /= scale
    return w


def resize_area(frame: np.ndarray, size: int) -> np.ndarray:
    """Resize a [H, W] frame (any real dtype) to [size, size] uint8 by area interpolation."""
    if frame.ndim != 2:
        raise ValueError(f"expected a [H, W] grayscale frame, got shape {frame.shape}")
    h, w = frame.shape
    out = area_weights(h, size) @ frame.astype(np.float32) @ area_weights(w, size).T
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def add_pixel_noise(frame: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add N(0, sigma^2) noise to a raw 0-255 frame and clip back to uint8 (the paper's noise test)."""
    if sigma <= 0:
        return frame
    noisy = frame.astype(np.float32) + rng.normal(0.0, sigma, size=frame.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def preprocess(
    frame: np.ndarray, size: int = 85, sigma: float = 0.0, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Raw grayscale frame -> (noise) -> area resize -> uint8 [size, size]."""
    if sigma > 0:
        if rng is None:
            raise ValueError("noise needs a seeded np.random.Generator")
        frame = add_pixel_noise(frame, sigma, rng)
    return resize_area(frame, size)
