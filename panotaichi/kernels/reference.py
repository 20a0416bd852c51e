"""The dense pure-PyTorch twin of the splatting kernels: every pixel against every Gaussian.

It implements the pinned splatting math directly and is differentiable by torch autograd, so
the tests use it as the independent reference for the Taichi kernels' outputs and gradients
(its backward is torch's). Stage by stage: `project_dense` is projection and binning (one global
depth order instead of per-tile lists), `_alpha` and `_layer` the rasterizer's compositing.
Memory is O(H*W*N): meant for small images (tests), not for SLAM.
"""

from __future__ import annotations

import torch

from panotaichi.kernels.config import ALPHA_MAX, ALPHA_MIN, LAYERS, NEAR, T_MIN
from panotaichi.types import RenderOutput


def _layer(alpha: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Front-to-back compositing of one layer.

    alpha (P,M) per pixel and Gaussian in depth order, already 0 where a pair contributes
    nothing; values (M,C). Returns (P,C) sum_i v_i a_i T_i and (P,) sum_i a_i T_i.
    """
    one_minus = 1.0 - alpha
    t_after = torch.cumprod(one_minus, dim=1)  # T after each Gaussian (inclusive product)
    t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
    # T is non-increasing, so "stop before the Gaussian that would bring T below T_MIN" keeps
    # exactly the Gaussians whose own T_after is still >= T_MIN.
    keep = (t_after >= T_MIN).to(alpha.dtype)
    w = alpha * t_before * keep
    return w @ values, w.sum(dim=1)


def _alpha(d2: torch.Tensor, r2d: torch.Tensor, opacity: torch.Tensor) -> torch.Tensor:
    """alpha (P,M) = min(0.99, o exp(-d^2 / (2 r2d^2))), zeroed below 1/255.

    d2 (P,M) squared pixel distances; r2d (M,) screen radii; opacity (M,).
    """
    a = torch.clamp(opacity * torch.exp(-d2 / (2.0 * r2d * r2d)), max=ALPHA_MAX)
    return torch.where(a >= ALPHA_MIN, a, torch.zeros_like(a))


def project_dense(means_cam: torch.Tensor, K: torch.Tensor):
    """The Gaussians in front of the near plane, front to back, and their screen centres.

    means_cam (N,3); K (3,3). Returns idx (M,) their ids, sorted by z (a stable sort keeps ties in
    index order, as the kernels' binning does); u, v, z (M,); f = (fx + fy) / 2, by which a
    radius r at depth z is f r / z pixels on screen.
    """
    z = means_cam[:, 2]
    idx = torch.nonzero(z > NEAR).flatten()
    idx = idx[torch.sort(z[idx], stable=True).indices]
    m = means_cam[idx]
    x, y, zs = m[:, 0], m[:, 1], m[:, 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return idx, fx * x / zs + cx, fy * y / zs + cy, zs, 0.5 * (fx + fy)


def render_dense(
    means_cam, rgb, radius, opacity, sem, sem_radius, sem_opacity, K, width, height, layers: str = "both"
) -> RenderOutput:
    """Render by dense evaluation; same signature and outputs as `panotaichi.kernels.render`.

    means_cam (N,3) camera-frame centres (OpenCV axes); rgb (N,3); radius (N,); opacity (N,);
    sem (N,3); sem_radius (N,); sem_opacity (N,); K (3,3); width, height in pixels.
    Returns RenderOutput with color (H,W,3), depth (H,W), alpha (H,W), semantic (H,W,3),
    semantic_alpha (H,W); the fields of a layer not asked for are None.
    """
    if layers not in LAYERS:
        raise ValueError(f"layers must be one of {LAYERS}, not {layers!r}")
    width, height = int(width), int(height)
    dtype, device = means_cam.dtype, means_cam.device
    idx, u, v, zs, f = project_dense(means_cam, K)
    rows = torch.arange(height, dtype=dtype, device=device)
    cols = torch.arange(width, dtype=dtype, device=device)
    pv, pu = torch.meshgrid(rows, cols, indexing="ij")
    d2 = (pu.reshape(-1, 1) - u) ** 2 + (pv.reshape(-1, 1) - v) ** 2  # (H*W, M)

    color = depth = alpha = semantic = semantic_alpha = None
    if layers in ("both", "color"):
        a = _alpha(d2, f * radius[idx] / zs, opacity[idx])
        vals, alpha = _layer(a, torch.cat([rgb[idx], zs[:, None]], dim=1))
        color = vals[:, :3].reshape(height, width, 3)
        depth = vals[:, 3].reshape(height, width)
        alpha = alpha.reshape(height, width)
    if layers in ("both", "semantic"):
        a = _alpha(d2, f * sem_radius[idx] / zs, sem_opacity[idx])
        vals, semantic_alpha = _layer(a, sem[idx])
        semantic = vals.reshape(height, width, 3)
        semantic_alpha = semantic_alpha.reshape(height, width)
    return RenderOutput(color, depth, alpha, semantic, semantic_alpha)
