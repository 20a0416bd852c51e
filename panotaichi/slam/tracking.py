"""Camera tracking: Adam on the pose alone against a fixed map snapshot (SplaTAM's loss and rule).

The pose is optimised as a correction (quaternion dq, translation dt) in the frame of the predicted
camera: x_cam = R(dq) (R0 x + t0) + dt. Starting at identity, rotations turn about the camera
centre rather than the world origin, which keeps rotation and translation decoupled, and the
predicted camera-frame centres are computed once per frame instead of once per iteration.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from panotaichi.config import TrackingConfig
from panotaichi.geometry import invert_pose, make_pose
from panotaichi.kernels.config import NEAR, TILE
from panotaichi.kernels.footprint import screen_footprint
from panotaichi.kernels.transform import rigid
from panotaichi.map.gaussians import MapSnapshot
from panotaichi.map.render import render_snapshot
from panotaichi.slam.keyframes import View
from panotaichi.slam.losses import masked_l1
from panotaichi.slam.pose import quat_to_rotmat_torch, world_to_camera
from panotaichi.types import Intrinsics


class TrackResult(NamedTuple):
    pose: np.ndarray  # (4,4) camera-to-world, float64
    loss: float  # the lowest tracking loss reached (the pose returned is the one that reached it)
    iterations: int
    seconds: float
    start: str = ""  # "odometry", "constant velocity" or "last pose" (SlamCore._guess); "" untracked


def near_view(
    snap: MapSnapshot, base: torch.Tensor, intr: Intrinsics, margin: float
) -> tuple[MapSnapshot, torch.Tensor]:
    """The Gaussians that can reach the image while the camera moves by a tracking correction.

    base (N,3): centres in the predicted camera. A Gaussian is kept when its colour footprint
    (the kernels' own culling radius, which tracking renders) comes within
    margin * max(width, height) pixels of the image, or when it lies near the camera plane
    (z in (-0.1 m, NEAR]), from where a small move could bring it in front. The rest cost
    projection and sorting on every iteration and never contribute: tracking renders a
    third of a 300k map at 320x240 (measured on the synthetic scene), 25 ms a step saved.
    """
    with torch.no_grad():
        z = base[:, 2]
        front = z > NEAR
        u, v, reach = screen_footprint(base, snap.radius, snap.opacity, intr.fx, intr.fy, intr.cx, intr.cy)
        reach = reach + margin * max(intr.width, intr.height)
        inside = (u + reach > 0) & (u - reach < intr.width - 1) & (v + reach > 0) & (v - reach < intr.height - 1)
        keep = torch.where(front, inside, z > -0.1).nonzero()[:, 0]
    if keep.numel() == base.shape[0]:
        return snap, base
    return MapSnapshot(*(t[keep] for t in snap)), base[keep]


def tracking_loss(out, view: View, cfg: TrackingConfig) -> torch.Tensor:
    """L1 depth + color_weight * L1 colour over pixels with depth and silhouette > threshold
    (infinite when no pixel qualifies: the map does not see this view).

    With normalize_by_silhouette, depth and colour are divided by the silhouette first: at a
    silhouette of 0.99 the raw rendered depth is 1% short (3 cm at 3 m), which otherwise biases
    the pose along the viewing direction."""
    mask = (view.depth > 0) & (out.alpha.detach() > cfg.silhouette_threshold)
    if not bool(mask.any()):
        return out.depth.new_tensor(math.inf)
    depth, color = out.depth, out.color
    if cfg.normalize_by_silhouette:  # the rendered values are short of 1 - alpha of the true ones
        a = out.alpha.clamp(min=1e-6)
        depth, color = depth / a, color / a[..., None]
    return masked_l1(depth, view.depth, mask) + cfg.color_weight * masked_l1(color, view.color, mask)


def downsampled(view: View, intr: Intrinsics, factor: int) -> tuple[View, Intrinsics]:
    """The view at 1/factor resolution: colour averaged over factor x factor blocks, depth averaged
    over blocks that are wholly valid (else 0); the image is first cropped to a multiple of factor
    at its right and bottom edges, which leaves the principal point where it is."""
    w, h = intr.width // factor * factor, intr.height // factor * factor
    crop = dataclasses.replace(intr, width=w, height=h)
    color = F.avg_pool2d(view.color[:h, :w].permute(2, 0, 1)[None], factor)[0].permute(1, 2, 0)
    depth = view.depth[:h, :w][None, None]
    full = F.avg_pool2d((depth > 0).float(), factor)[0, 0] == 1.0
    depth = torch.where(full, F.avg_pool2d(depth, factor)[0, 0], torch.zeros_like(full, dtype=depth.dtype))
    return View(view.frame, color.contiguous(), depth, view.c2w), crop.resized(w // factor, h // factor)


def _refine(
    snap: MapSnapshot,
    base: torch.Tensor,
    view: View,
    intr: Intrinsics,
    cfg: TrackingConfig,
    iterations: int,
    dq0: torch.Tensor,
    dt0: torch.Tensor,
    full_width: int,
) -> tuple[float, torch.Tensor, torch.Tensor, int]:
    """Adam on a pose correction (dq, dt) from (dq0, dt0). base (N,3): centres in the predicted
    camera; full_width: the image width at full resolution (intr may be a coarse level).
    Returns (best loss, its dq, its dt, iterations run)."""
    dq = dq0.clone().requires_grad_(True)
    dt = dt0.clone().requires_grad_(True)
    scale = 1.0  # step-size factor, cut by cfg.lr_decay on each plateau

    def adam():
        return torch.optim.Adam(
            [{"params": [dq], "lr": cfg.lr_rotation * scale}, {"params": [dt], "lr": cfg.lr_translation * scale}]
        )

    opt = adam()
    best = (math.inf, dq0.clone(), dt0.clone())
    since_best, decays, it = 0, 0, 0
    # Keep the tile count (and so the CPU tasks per kernel) at a coarse level: with 16-pixel
    # tiles a 160x120 render held 4x the Gaussians per tile and cost 85% of the full one.
    tile = max(4, TILE * intr.width // full_width)
    for it in range(1, iterations + 1):
        R = quat_to_rotmat_torch(dq)
        out = render_snapshot(snap, rigid(base, R, dt), intr, tile=tile)
        loss = tracking_loss(out, view, cfg)
        value = float(loss.detach())
        if not math.isfinite(value):
            break
        improved = value < best[0] * (1.0 - cfg.early_stop_rel_tol)
        since_best = 0 if improved else since_best + 1
        if value < best[0]:  # the pose that produced this loss: the parameters before the step
            best = (value, dq.detach().clone(), dt.detach().clone())
        if since_best >= cfg.early_stop_patience:
            if decays >= cfg.max_lr_decays:
                if cfg.early_stop:
                    break
            else:  # Adam's fixed step oscillates around the minimum: restart from the best, smaller
                decays += 1
                scale *= cfg.lr_decay
                since_best = 0
                with torch.no_grad():
                    dq.copy_(best[1])
                    dt.copy_(best[2])
                opt = adam()
                continue
        if it == iterations:  # the step would give a pose that is never scored: skip its backward
            break
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return best[0], best[1], best[2], it


def track_frame(
    snap: MapSnapshot, view: View, init_c2w: np.ndarray, intr: Intrinsics, cfg: TrackingConfig
) -> tuple[np.ndarray, float, int]:
    """Refine the pose of `view` from init_c2w (4,4): the first cfg.coarse_iterations at
    1/cfg.coarse_factor resolution (a quarter of the cost each), the rest at full resolution.
    Returns (best c2w, best full-resolution loss, iterations run)."""
    with torch.no_grad():
        base = world_to_camera(snap.means, init_c2w)  # (N,3) in the predicted camera frame
    if cfg.cull_margin > 0:
        snap, base = near_view(snap, base, intr, cfg.cull_margin)
    q = torch.tensor([0.0, 0.0, 0.0, 1.0], device=base.device)
    t = torch.zeros(3, device=base.device)
    coarse = min(cfg.coarse_iterations, cfg.iterations) if cfg.coarse_factor > 1 else 0
    done = 0
    if coarse:
        small, small_intr = downsampled(view, intr, cfg.coarse_factor)
        loss, q, t, done = _refine(snap, base, small, small_intr, cfg, coarse, q, t, intr.width)
    loss, q, t, fine = _refine(snap, base, view, intr, cfg, cfg.iterations - coarse, q, t, intr.width)
    with torch.no_grad():
        R = quat_to_rotmat_torch(q).double().cpu().numpy()
    delta = make_pose(R, t.double().cpu().numpy())  # predicted camera -> refined camera
    w2c = delta @ invert_pose(init_c2w)
    return invert_pose(w2c), loss, done + fine
