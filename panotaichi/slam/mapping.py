"""Mapping: Adam on centre, colour, radius and opacity over a window of views, and pruning."""

from __future__ import annotations

import torch

from panotaichi.config import MappingConfig
from panotaichi.map.gaussians import GEOMETRY_FIELDS, GaussianMap
from panotaichi.slam.keyframes import View
from panotaichi.slam.losses import masked_l1, ssim
from panotaichi.slam.pose import world_to_camera
from panotaichi.map.render import render_snapshot
from panotaichi.types import Intrinsics


def mapping_loss(out, view: View, cfg: MappingConfig) -> torch.Tensor:
    """SplaTAM's mapping loss: depth_weight * L1 depth (pixels with depth) + color_weight *
    ((1 - ssim_weight) * L1 colour + ssim_weight * (1 - SSIM)) over the whole image."""
    l1 = (out.color - view.color).abs().mean()
    structure = ssim(out.color, view.color, target=view.ssim_target())
    photometric = (1.0 - cfg.ssim_weight) * l1 + cfg.ssim_weight * (1.0 - structure)
    return cfg.depth_weight * masked_l1(out.depth, view.depth, view.depth > 0) + cfg.color_weight * photometric


def prune_mask(gmap: GaussianMap, cfg: MappingConfig, max_radius: float) -> torch.Tensor:
    """(N,) bool: True for the Gaussians to keep (opacity >= prune_opacity and radius <= max_radius)."""
    with torch.no_grad():
        opacity = torch.sigmoid(gmap.param("opacity_logit")[:, 0])
        radius = torch.exp(gmap.param("log_radius")[:, 0])
        return (opacity >= cfg.prune_opacity) & (radius <= max_radius)


def means_lr(cfg: MappingConfig, intr: Intrinsics) -> float:
    """lr_means holds at focal length lr_means_reference_focal; a centre's step should be a fixed
    share of a pixel's footprint (depth / f), so it grows as the focal length shrinks."""
    if cfg.lr_means_reference_focal <= 0:
        return cfg.lr_means
    return cfg.lr_means * cfg.lr_means_reference_focal / (0.5 * (intr.fx + intr.fy))


def _optimizer(
    gmap: GaussianMap, cfg: MappingConfig, lr_means: float, state: dict | None = None, keep: torch.Tensor | None = None
) -> torch.optim.Adam:
    """Adam over the map's geometry leaves; carries Adam's moments over a pruning when given."""
    lrs = {"means": lr_means, "colors": cfg.lr_colors, "log_radius": cfg.lr_log_radius, "opacity_logit": cfg.lr_opacity}
    params = gmap.geometry_params()
    # fused: one kernel over all four tensors, 17 -> 5 ms a step at 300k Gaussians on the CPU
    opt = torch.optim.Adam([{"params": [params[k]], "lr": lrs[k], "name": k} for k in GEOMETRY_FIELDS], fused=True)
    if state is not None:
        for k in GEOMETRY_FIELDS:
            old = state.get(k)
            if old:
                opt.state[params[k]] = {
                    "step": old["step"],
                    "exp_avg": old["exp_avg"][keep],
                    "exp_avg_sq": old["exp_avg_sq"][keep],
                }
    return opt


def _moments(opt: torch.optim.Adam) -> dict:
    return {g["name"]: opt.state.get(g["params"][0], {}) for g in opt.param_groups}


def map_window(
    gmap: GaussianMap,
    window: list[View],
    intr: Intrinsics,
    cfg: MappingConfig,
    max_radius: float,
    generator: torch.Generator,
) -> tuple[float, int, int]:
    """Run cfg.iterations steps, each on one view drawn at random from the window (SplaTAM), pruning
    every cfg.prune_every steps and at the end. Caller holds gmap.lock.

    Returns (mean loss of the last steps, iterations, Gaussians pruned).
    """
    pruned = 0
    if gmap.n == 0 or not window or cfg.iterations <= 0:
        return 0.0, 0, 0
    lr_means = means_lr(cfg, intr)
    opt = _optimizer(gmap, cfg, lr_means)
    losses = []
    for it in range(1, cfg.iterations + 1):
        view = window[int(torch.randint(len(window), (1,), generator=generator))]
        snap = gmap.activated()
        out = render_snapshot(snap, world_to_camera(snap.means, view.c2w), intr)
        loss = mapping_loss(out, view, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if it % cfg.prune_every == 0 or it == cfg.iterations:
            keep = prune_mask(gmap, cfg, max_radius)
            if not bool(keep.all()):
                moments = _moments(opt)
                pruned += gmap.keep(keep)
                if gmap.n == 0:
                    break
                opt = _optimizer(gmap, cfg, lr_means, moments, keep)
    tail = losses[-min(len(losses), 10) :]
    return sum(tail) / len(tail), it, pruned
