"""Image losses in torch: masked L1 and SSIM (11x11 Gaussian window, sigma 1.5, as 3DGS/SplaTAM)."""

from __future__ import annotations

import functools

import torch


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
def _band(n: int, size: int, sigma: float, device: str, dtype: torch.dtype) -> torch.Tensor:
    """(n,n) B with B[j, i] = g[j - i + size // 2] (0 off the band): x @ B filters the rows of x
    by the normalised Gaussian window g with zero padding."""
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    i = torch.arange(n)
    tap = i[:, None] - i[None, :] + size // 2
    inside = (tap >= 0) & (tap < size)
    return torch.where(inside, g[tap.clamp(0, size - 1)], torch.zeros(())).to(device, dtype)


def _blur(planes: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """planes (K,H,W) blurred by the normalised Gaussian window (zero padding), a row then a
    column filter, each as a product with a banded matrix: half the time of the grouped
    1-D convolutions forward and backward on the CPU (docs/PERFORMANCE.md)."""
    k, h, w = planes.shape
    key = (str(planes.device), planes.dtype)
    rows = (planes.reshape(k * h, w) @ _band(w, size, sigma, *key)).reshape(k, h, w)
    return torch.matmul(_band(h, size, sigma, *key).T, rows)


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
