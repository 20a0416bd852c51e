"""Image and depth metrics over [0, 1] images: PSNR, SSIM (Wang et al. 2004: Gaussian window 11,
sigma 1.5, K1 = 0.01, K2 = 0.03), depth L1 over the pixels with valid ground-truth depth, and a
running mean that skips NaN."""

from __future__ import annotations

import cv2
import numpy as np


def psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio in dB of images in [0, 1].

    pred, gt (H,W) or (H,W,C); mask (H,W) bool selects the pixels scored (all channels).
    Identical images give +inf.
    """
    diff2 = (np.asarray(pred, np.float64) - np.asarray(gt, np.float64)) ** 2
    if mask is not None:
        diff2 = diff2[np.asarray(mask, bool)]
    if diff2.size == 0:
        raise ValueError("psnr: no pixels to score")
    mse = float(diff2.mean())
    return float("inf") if mse == 0.0 else float(-10.0 * np.log10(mse))


SSIM_WINDOW = 11
SSIM_SIGMA = 1.5


def ssim(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean SSIM of images in [0, 1] (Wang et al. 2004), averaged over channels.

    pred, gt (H,W) or (H,W,C), H and W >= 11. The local statistics use an 11x11 Gaussian
    window (sigma 1.5) and only windows that lie wholly inside the image are averaged (the
    'valid' region of the reference MATLAB code), so no border padding enters the score.
    """
    x = np.asarray(pred, np.float64)
    y = np.asarray(gt, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"ssim: shapes differ {x.shape} vs {y.shape}")
    if x.ndim == 2:
        x, y = x[..., None], y[..., None]
    r = SSIM_WINDOW // 2
    if x.shape[0] < SSIM_WINDOW or x.shape[1] < SSIM_WINDOW:
        raise ValueError(f"ssim needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW}")
    c1, c2 = 0.01**2, 0.03**2

    def blur(a):  # (H,W,C) -> interior (H-10,W-10,C); the border mode cannot reach the interior
        out = cv2.GaussianBlur(a, (SSIM_WINDOW, SSIM_WINDOW), SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)
        out = out.reshape(a.shape)
        return out[r:-r, r:-r]

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    smap = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(smap.mean(axis=(0, 1)).mean())


def depth_l1(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean |pred - gt| over the pixels where gt > 0, in the unit of the inputs.

    A pixel the renderer left empty (pred = 0) where gt is valid counts with its full error:
    missing geometry is an error, not an excuse. NaN when gt has no valid pixel.
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    valid = gt > 0
    if not valid.any():
        return float("nan")
    return float(np.abs(pred[valid] - gt[valid]).mean())


class MeanAccumulator:
    """Mean of per-frame scores (PSNR, SSIM, depth L1 are averaged over frames, as SplaTAM does)."""

    def __init__(self):
        self.total = 0.0
        self.count = 0

    def add(self, value: float) -> None:
        if not np.isnan(value):
            self.total += value
            self.count += 1

    def mean(self) -> float | None:
        return self.total / self.count if self.count else None
