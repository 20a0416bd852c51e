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
def _taps(size: int, sigma: float) -> tuple[float, ...]:
    """The normalised Gaussian window of `size` taps, as Python floats (exactly symmetric)."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return tuple(float(v) for v in g / g.sum())


def _filter(planes: torch.Tensor, dim: int, taps: tuple[float, ...]) -> torch.Tensor:
    """planes filtered along `dim` by the taps with zero padding: one multiply-add over the
    padded planes per tap, 3-4x faster on the CPU than a product with the dense banded matrix,
    which spends most of its work on the band's zeros (docs/PERFORMANCE.md)."""
    half, n = len(taps) // 2, planes.shape[dim]
    pad = [0, 0] * (planes.ndim - 1 - dim) + [half, half]
    padded = torch.nn.functional.pad(planes, pad)
    out = padded.narrow(dim, 0, n) * taps[0]
    for i in range(1, len(taps)):
        out.add_(padded.narrow(dim, i, n), alpha=taps[i])
    return out


def _blur(planes: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """planes (K,H,W) blurred by the normalised Gaussian window (zero padding), a row then a
    column filter. The operator is symmetric (a symmetric window, zero padding at both ends),
    so it is its own adjoint: `_SSIM.backward` blurs the gradients with it."""
    taps = _taps(size, sigma)
    return _filter(_filter(planes, 2, taps), 1, taps)


def ssim_target(b: torch.Tensor, size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """The target's local moments for `ssim`: b (H,W,C) -> (2C,H,W), its blurred values and squares.
    A target that several steps compare against (a mapping keyframe) needs them once."""
    with torch.no_grad():
        y = b.permute(2, 0, 1)
        return _blur(torch.cat([y, y * y]), size, sigma)


_C1, _C2 = 0.01**2, 0.03**2


class _SSIM(torch.autograd.Function):
    """Mean SSIM with its gradient in closed form: autograd through the blurs and the dozen
    element-wise products keeps every intermediate and runs twice the operations.

    With s = A1 A2 / (B1 B2), A1 = 2 mx my + c1, A2 = 2 (xy - mx my) + c2,
    B1 = mx^2 + my^2 + c1, B2 = (xx - mx^2) + (yy - my^2) + c2 and mx, xx, xy the blurred
    x, x^2, x y: dL/dx = blur(dL/dmx) + 2 x blur(dL/dxx) + y blur(dL/dxy), the blur being
    its own adjoint. B1, B2 >= c1, c2 > 0, so only they are divided by."""

    @staticmethod
    def forward(ctx, x, y, my, yy, size, sigma):  # x, y, my, yy (C,H,W)
        mx, xx, xy = _blur(torch.cat([x, x * x, x * y]), size, sigma).split(x.shape[0])
        a1, a2 = 2 * mx * my + _C1, 2 * (xy - mx * my) + _C2
        b1, b2 = mx * mx + my * my + _C1, (xx - mx * mx) + (yy - my * my) + _C2
        s = (a1 * a2) / (b1 * b2)
        ctx.save_for_backward(x, y, mx, my, a1, a2, b1, b2, s)
        ctx.size, ctx.sigma = size, sigma
        return s.mean()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        x, y, mx, my, a1, a2, b1, b2, s = ctx.saved_tensors
        scale = grad / s.numel()
        inv_b = scale / (b1 * b2)
        d_a1, d_a2 = a2 * inv_b, a1 * inv_b  # dL/dA1, dL/dA2
        d_b1, d_b2 = -scale * s / b1, -scale * s / b2
        d_mx = 2 * (my * (d_a1 - d_a2) + mx * (d_b1 - d_b2))
        g_mx, g_xx, g_xy = _blur(torch.cat([d_mx, d_b2, 2 * d_a2]), ctx.size, ctx.sigma).split(x.shape[0])
        return g_mx + 2 * x * g_xx + y * g_xy, None, None, None, None, None


def ssim(
    a: torch.Tensor, b: torch.Tensor, size: int = 11, sigma: float = 1.5, target: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean SSIM of two images a, b (H,W,C) in [0,1] (zero padding at the borders, as 3DGS);
    differentiable in a only (b is the data).

    target: `ssim_target(b)` when the caller keeps it, else computed here; the rendering a is
    blurred for its own moments only (a, a^2, a*b: 3C planes instead of 5C, forward and backward).
    """
    my, yy = (ssim_target(b, size, sigma) if target is None else target).split(a.shape[-1])
    return _SSIM.apply(a.permute(2, 0, 1), b.detach().permute(2, 0, 1), my, yy, size, sigma)
