"""Image losses in torch: masked L1 and SSIM (11x11 Gaussian window, sigma 1.5, as 3DGS/SplaTAM)."""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, reduce: str = "mean") -> torch.Tensor:
    """pred, target (H,W) or (H,W,C); mask (H,W) bool. Mean or sum of |pred - target| over masked pixels."""
    err = (pred - target).abs()
    if err.ndim == 3:
        err = err.sum(-1)  # channels of a pixel add up, as SplaTAM's per-pixel colour L1
    # A select, not err[mask]: boolean indexing is a nonzero and a gather (and a scatter in
    # backward), twice the time at 320x240 (1.5 vs 0.7 ms with backward); a select, unlike a
    # product with the mask, keeps an inf outside the mask out of the sum.
    total = torch.where(mask, err, 0.0).sum()
    if reduce == "sum":
        return total
    return total / max(int(mask.sum()), 1)


@functools.lru_cache(maxsize=8)
def _window_1d(size: int, sigma: float, channels: int, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return (g / g.sum()).expand(channels, 1, 1, size).contiguous().to(device)


def _blur(planes: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """planes (K,H,W) blurred by the normalised Gaussian window (zero padding), a row then a
    column filter (2 x size taps instead of size^2)."""
    k = planes.shape[0]
    w = _window_1d(size, sigma, k, str(planes.device))
    pad = size // 2
    return F.conv2d(
        F.conv2d(planes[None], w, padding=(0, pad), groups=k), w.transpose(2, 3), padding=(pad, 0), groups=k
    )[0]


def ssim_target(b: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """The target's local moments for `ssim`: b (H,W,C) -> (2C,H,W), its blurred values and squares.
    A target that several steps compare against (a mapping keyframe) needs them once."""
    y = b.permute(2, 0, 1)
    return _blur(torch.cat([y, y * y]), size, sigma)


def ssim(
    a: torch.Tensor, b: torch.Tensor, size: int = 11, sigma: float = 1.5, target: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean SSIM of two images a, b (H,W,C) in [0,1] (zero padding at the borders, as 3DGS).

    target: `ssim_target(b)` when the caller keeps it, else computed here; the rendering a is
    blurred for its own moments only (a, a^2, a*b: 3C planes instead of 5C, forward and backward).
    """
    c = a.shape[-1]
    x, y = a.permute(2, 0, 1), b.permute(2, 0, 1)
    mx, xx, xy = _blur(torch.cat([x, x * x, x * y]), size, sigma).split(c)
    my, yy = (ssim_target(b, size, sigma) if target is None else target).split(c)
    sxx, syy, sxy = xx - mx * mx, yy - my * my, xy - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean()
