"""New Gaussians from a frame: back-projection, PanoSLAM's initialisation rule, the densification mask (Eq. 5)."""

from __future__ import annotations

import numpy as np
import torch

from panotaichi.config import DensifyConfig
from panotaichi.types import Intrinsics, RenderOutput


def pixel_grid(intr: Intrinsics, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(H,W) column and row coordinates of the pixel centres (a pixel's centre is at (col,row))."""
    rows, cols = torch.meshgrid(
        torch.arange(intr.height, dtype=torch.float32, device=device),
        torch.arange(intr.width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return cols, rows


def backproject(depth: torch.Tensor, intr: Intrinsics, mask: torch.Tensor) -> torch.Tensor:
    """depth (H,W) metres, mask (H,W) bool -> camera-frame points (M,3) of the masked pixels."""
    cols, rows = pixel_grid(intr, depth.device)
    z = depth[mask]
    return torch.stack([(cols[mask] - intr.cx) / intr.fx * z, (rows[mask] - intr.cy) / intr.fy * z, z], 1)


def subsample_mask(mask: torch.Tensor, step: int) -> torch.Tensor:
    """Keep only every `step`-th pixel in each axis of mask (H,W) bool."""
    if step <= 1:
        return mask
    grid = torch.zeros_like(mask)
    grid[::step, ::step] = True
    return mask & grid


def gaussians_from_pixels(
    color: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, c2w: np.ndarray, intr: Intrinsics, step: int = 1
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PanoSLAM's initialisation for the pixels of mask (H,W) that have depth: centre = back-projected
    depth (world), radius = depth / f (one pixel; `step` pixels when subsampled), colour = pixel colour.

    color (H,W,3) in [0,1], depth (H,W) metres -> means (M,3), colors (M,3), radius (M,).
    """
    mask = subsample_mask(mask & (depth > 0), step)
    pts = backproject(depth, intr, mask)
    T = torch.as_tensor(c2w, dtype=torch.float32, device=depth.device)
    means = pts @ T[:3, :3].T + T[:3, 3]
    radius = depth[mask] * (step / (0.5 * (intr.fx + intr.fy)))
    return means, color[mask], radius


def densify_mask(out: RenderOutput, depth: torch.Tensor, cfg: DensifyConfig) -> torch.Tensor:
    """Paper Eq. 5 over pixels with measured depth: silhouette < t, or semantic silhouette < t, or the
    rendered depth lies behind the measured one by more than `depth_error_factor` x the median error.

    out: a render of both layers at the frame's pose; depth (H,W) measured -> (H,W) bool.
    """
    valid = depth > 0
    err = (out.depth - depth).abs()
    median = err[valid].median() if bool(valid.any()) else err.new_zeros(())
    behind = (out.depth > depth) & (err > cfg.depth_error_factor * median)
    sparse = out.alpha < cfg.silhouette_threshold
    if out.semantic_alpha is not None:
        sparse = sparse | (out.semantic_alpha < cfg.silhouette_threshold)
    return valid & (sparse | behind)
