"""Frame preprocessing: Gaussian pixel noise, gray conversion, an area-interpolated resize to a square
uint8 frame.

The resize and the gray conversion are OpenCV's (``cv2.resize`` with INTER_AREA, ``cv2.cvtColor`` with
RGB2GRAY), faster than the numpy forms here on the actor's frames. The numpy forms
stay as the exact reference (:func:`resize_area_exact`, two small matrix products with pixel-area
overlap weights, which is what INTER_AREA computes when shrinking; :func:`rgb_to_gray_exact`, BT.601
in float32) and as the fallback where OpenCV is not installed; the two agree to within one gray level
(``tests/env/test_preprocess.py`` checks it on real ViZDoom frames).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt

cv2: Any
try:
    import cv2
except ImportError:  # pragma: no cover - the numpy reference below is the fallback
    cv2 = None
else:
    cv2.setNumThreads(1)  # one thread per process, like BLAS and torch (common/__init__.py)


@lru_cache(maxsize=16)
def area_weights(src: int, dst: int) -> npt.NDArray[np.float32]:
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
    """Resize a [H, W] frame (any real dtype) to [size, size] uint8 by area interpolation: OpenCV's
    INTER_AREA for uint8 frames (within one gray level of :func:`resize_area_exact`), else the exact form."""
    if frame.ndim != 2:
        raise ValueError(f"expected a [H, W] grayscale frame, got shape {frame.shape}")
    if cv2 is not None and frame.dtype == np.uint8 and size <= min(frame.shape):
        resized: np.ndarray = cv2.resize(
            np.ascontiguousarray(frame), (size, size), interpolation=cv2.INTER_AREA
        )
        return resized
    return resize_area_exact(frame, size)


def resize_area_exact(frame: np.ndarray, size: int) -> np.ndarray:
    """Resize a [H, W] frame (any real dtype) to [size, size] uint8 by exact area interpolation in
    float32 (two matrix products with the overlap weights): the reference :func:`resize_area` is held to."""
    if frame.ndim != 2:
        raise ValueError(f"expected a [H, W] grayscale frame, got shape {frame.shape}")
    h, w = frame.shape
    out: npt.NDArray[np.float32] = area_weights(h, size) @ frame.astype(np.float32) @ area_weights(w, size).T
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


# ITU-R BT.601 luma, what OpenCV's cvtColor(RGB2GRAY) computes: the paper's AI node converts the State
# node's RGB frame to gray this way. (ViZDoom's own GRAY8 is close to BT.709: 0.21 R + 0.71 G + 0.08 B.)
BT601 = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def rgb_to_gray(frame: np.ndarray) -> np.ndarray:
    """[H, W, 3] RGB uint8 -> [H, W] gray uint8 (BT.601): OpenCV's cvtColor(RGB2GRAY) for uint8 frames
    (its fixed-point weights: within one gray level of :func:`rgb_to_gray_exact`), else the exact form."""
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"expected an [H, W, 3] RGB frame, got shape {frame.shape}")
    if cv2 is not None and frame.dtype == np.uint8:
        gray: np.ndarray = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
        return gray
    return rgb_to_gray_exact(frame)


def rgb_to_gray_exact(frame: np.ndarray) -> np.ndarray:
    """[H, W, 3] RGB -> [H, W] gray uint8: BT.601 in float32, rounded to nearest (the reference)."""
    if frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(f"expected an [H, W, 3] RGB frame, got shape {frame.shape}")
    luma: npt.NDArray[np.float32] = frame.astype(np.float32) @ BT601
    return np.clip(np.rint(luma), 0, 255).astype(np.uint8)


def add_pixel_noise(frame: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add N(0, sigma^2) noise to a raw 0-255 frame and clip back to uint8 (the paper's noise test)."""
    if sigma <= 0:
        return frame
    noisy = rng.standard_normal(frame.shape, dtype=np.float32)  # float32 draws: faster than float64's
    noisy *= sigma
    noisy += frame
    np.rint(noisy, out=noisy)
    np.clip(noisy, 0, 255, out=noisy)
    return noisy.astype(np.uint8)


def preprocess(
    frame: np.ndarray, size: int = 85, sigma: float = 0.0, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Raw grayscale frame -> (noise) -> area resize -> uint8 [size, size]."""
    if sigma > 0:
        if rng is None:
            raise ValueError("noise needs a seeded np.random.Generator")
        frame = add_pixel_noise(frame, sigma, rng)
    return resize_area(frame, size)
