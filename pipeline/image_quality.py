"""Image quality of a synthesised view against the true one: PSNR and SSIM over a mask.

Shared by the fidelity report (:mod:`exaug.stages.fidelity`, view synthesis against the synthetic
worlds' truth) and DVMPC's predictor check (:mod:`exaug.trainer.dvmpc.train`).  Images are RGB
uint8 (H, W, 3); ``mask`` (H, W) bool picks the compared pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) of uint8 images (H, W, 3) over ``mask`` (H, W)."""
    if not mask.any():
        return float("nan")
    d = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    mse = float(np.mean(d * d))
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray, sigma: float = 1.5) -> float:
    """Mean SSIM of uint8 images (H, W, 3) over ``mask`` eroded by the window radius.

    Pixels outside ``mask`` are set to the masked mean in both images before
    filtering, so they pull windows near the edge of the mask towards a flat patch
    rather than towards black."""
    m = mask.astype(bool)
    if not m.any():
        return float("nan")
    r = int(math.ceil(3 * sigma))
    k = 2 * r + 1
    er = cv2.erode(m.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    if not er.any():
        er = m
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    vals = []
    for ch in range(3):
        x = a[..., ch].astype(np.float64)
        y = b[..., ch].astype(np.float64)
        x = np.where(m, x, x[m].mean())
        y = np.where(m, y, y[m].mean())
        blur = lambda z: cv2.GaussianBlur(z, (k, k), sigma)  # noqa: E731
        mx, my = blur(x), blur(y)
        sxx = blur(x * x) - mx * mx
        syy = blur(y * y) - my * my
        sxy = blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(s[er])
    return float(np.mean(np.concatenate(vals)))
