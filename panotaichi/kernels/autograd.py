"""`render`: the torch.autograd.Function around the Taichi tile pipeline.

Forward and backward each run as one job on the Taichi owner thread (`backend.launch`), since
autograd may call backward from its own thread. Tensors reach the kernels contiguous, detached
and in the dtype of means_cam (float32, or float64 for gradcheck: a separate compiled set).
"""

from __future__ import annotations

import torch

from panotaichi import backend
from panotaichi.kernels.binning import bin_pairs
from panotaichi.kernels.config import LAYERS, TILE, KernelConfig
from panotaichi.kernels.project import project_kernels
from panotaichi.kernels.rasterize import raster_kernels
from panotaichi.types import RenderOutput

_DTYPES = {torch.float32: "f32", torch.float64: "f64"}


def _forward_job(cfg: KernelConfig, means, radius, opacity, vals, k4, width, height):
    """Project, bin, rasterize. Shapes: means (N,3); radius, opacity (L,N); vals (L,N,3)."""
    dev, dt = means.device, means.dtype
    n, n_layers = means.shape[0], radius.shape[0]
    tiles_x, tiles_y = -(-width // cfg.tile), -(-height // cfg.tile)
    proj_f, _ = project_kernels(cfg)
    uvz = torch.empty(n, 3, dtype=dt, device=dev)
    r2d = torch.empty(n_layers, n, dtype=dt, device=dev)
    cull = torch.empty(n_layers, n, dtype=dt, device=dev)
    rect = torch.empty(n, 4, dtype=torch.int32, device=dev)
    tile_counts = torch.zeros(tiles_x * tiles_y, dtype=torch.int32, device=dev)
    if n:
        proj_f(means, radius, opacity, *k4, width, height, tiles_x, uvz, r2d, cull, rect,
               tile_counts)
    tile_start, pairs = bin_pairs(cfg, rect, uvz[:, 2], tile_counts, tiles_x)
    out_vals = torch.zeros(n_layers, height, width, 3, dtype=dt, device=dev)
    out_depth = torch.zeros(height if cfg.color else 1, width if cfg.color else 1, dtype=dt,
                            device=dev)
    out_alpha = torch.zeros(n_layers, height, width, dtype=dt, device=dev)
    t_final = torch.ones(n_layers, height, width, dtype=dt, device=dev)
    last = torch.zeros(n_layers, height, width, dtype=torch.int32, device=dev)
    raster_f, _ = raster_kernels(cfg)
    raster_f(tile_start, pairs, uvz, r2d, cull, opacity, vals, width, height, tiles_x,
             out_vals, out_depth, out_alpha, t_final, last)
    saved = (uvz, r2d, cull, tile_start, pairs, t_final, last)
    return out_vals, out_depth, out_alpha, saved


def _backward_job(cfg: KernelConfig, means, radius, opacity, vals, k4, width, height, saved,
                  g_vals, g_depth, g_alpha):
    """Gradients in screen space, then through the projection. Returns per-Gaussian grads."""
    uvz, r2d, cull, tile_start, pairs, t_final, last = saved
    dev, dt = means.device, means.dtype
    n = means.shape[0]
    tiles_x = -(-width // cfg.tile)
    g_uvz = torch.zeros(n, 3, dtype=dt, device=dev)
    g_r2d = torch.zeros_like(radius)
    g_opac = torch.zeros_like(opacity)
    g_v = torch.zeros_like(vals)
    _, raster_b = raster_kernels(cfg)
    raster_b(tile_start, pairs, uvz, r2d, cull, opacity, vals, width, height, tiles_x,
             t_final, last, g_vals, g_depth, g_alpha, torch.empty_like(t_final),
             torch.empty_like(t_final), g_uvz, g_r2d, g_opac, g_v)
    g_means = torch.zeros(n, 3, dtype=dt, device=dev)
    g_radius = torch.zeros_like(radius)
    if n:
        project_kernels(cfg)[1](means, radius, k4[0], k4[1], g_uvz, g_r2d, g_means, g_radius)
    return g_means, g_radius, g_opac, g_v, g_uvz, g_r2d


def _k_grad(means, radius, g_uvz, g_r2d):
    """(3,3) dL/dK from the screen-space gradients (u = fx x/z + cx, r2d = (fx+fy)/2 r/z)."""
    z = means[:, 2]
    ok = z > 0.01
    iz = torch.where(ok, 1.0 / torch.where(ok, z, torch.ones_like(z)), torch.zeros_like(z))
    gr = (g_r2d * radius * iz).sum() * 0.5
    gk = torch.zeros(3, 3, dtype=means.dtype, device=means.device)
    gk[0, 0] = (g_uvz[:, 0] * means[:, 0] * iz).sum() + gr
    gk[1, 1] = (g_uvz[:, 1] * means[:, 1] * iz).sum() + gr
    gk[0, 2] = g_uvz[:, 0].sum()
    gk[1, 2] = g_uvz[:, 1].sum()
    return gk


class _Render(torch.autograd.Function):
    """Inputs after ctx: cfg, width, height, then the ten tensors of `render` (None allowed for
    a layer that is not rendered). Outputs: the rendered fields only, in RenderOutput order."""

    @staticmethod
    def forward(ctx, cfg, width, height, means, rgb, radius, opacity, sem, sem_radius,
                sem_opacity, K):
        k4 = [float(x) for x in K.detach().cpu()[[0, 1, 0, 1], [0, 1, 2, 2]]]  # fx fy cx cy
        layers = ([(rgb, radius, opacity)] if cfg.color else []) + \
            ([(sem, sem_radius, sem_opacity)] if cfg.semantic else [])
        dt = means.dtype

        def stack(i):  # (L,...) detached, contiguous, in the kernels' dtype
            return torch.stack([lay[i].detach().to(dt) for lay in layers]).contiguous()

        means_d, vals_l, radius_l, opac_l = means.detach().contiguous(), stack(0), stack(1), stack(2)
        out_vals, out_depth, out_alpha, saved = backend.launch(
            _forward_job, cfg, means_d, radius_l, opac_l, vals_l, k4, width, height)
        ctx.cfg, ctx.k4, ctx.size, ctx.saved = cfg, k4, (width, height), saved
        ctx.dtypes = [None if t is None else t.dtype
                      for t in (means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K)]
        ctx.save_for_backward(means_d, radius_l, opac_l, vals_l)
        outs = []
        for l in range(len(layers)):
            outs += [out_vals[l], out_alpha[l]]
        if cfg.color:
            outs.insert(1, out_depth)
        return tuple(outs)

    @staticmethod
    def backward(ctx, *grads):
        cfg = ctx.cfg
        means, radius_l, opac_l, vals_l = ctx.saved_tensors
        grads = [g.to(means.dtype).contiguous() for g in grads]
        g_depth = grads.pop(1) if cfg.color else torch.zeros(1, 1, dtype=means.dtype,
                                                             device=means.device)
        g_vals = torch.stack(grads[0::2]).contiguous()
        g_alpha = torch.stack(grads[1::2]).contiguous()
        g_means, g_radius, g_opac, g_v, g_uvz, g_r2d = backend.launch(
            _backward_job, cfg, means, radius_l, opac_l, vals_l, ctx.k4, *ctx.size, ctx.saved,
            g_vals, g_depth, g_alpha)
        res = [None] * 8  # means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K
        res[0] = g_means
        if cfg.color:
            res[1:4] = [g_v[0], g_radius[0], g_opac[0]]
        if cfg.semantic:
            res[4:7] = [g_v[-1], g_radius[-1], g_opac[-1]]
        need = ctx.needs_input_grad[3:]
        if need[7]:
            res[7] = _k_grad(means, radius_l, g_uvz, g_r2d)
        res = [r.to(d) if (r is not None and n) else None
               for r, d, n in zip(res, ctx.dtypes, need)]
        return (None, None, None, *res)


def render(means_cam, rgb, radius, opacity, sem, sem_radius, sem_opacity, K, width, height, *,
           layers: str = "both", tile: int = TILE, pixel_threads: bool | None = None
           ) -> RenderOutput:
    """Splat N Gaussians into a width x height image; differentiable in every float input.

    means_cam (N,3) camera-frame centres, OpenCV axes; rgb (N,3); radius (N,); opacity (N,);
    sem (N,3); sem_radius (N,); sem_opacity (N,); K (3,3); activated values, not logits.
    Returns RenderOutput: color (H,W,3), depth (H,W), alpha (H,W), semantic (H,W,3),
    semantic_alpha (H,W). layers="color" renders (and differentiates) only the first three and
    leaves the others None (sem, sem_radius, sem_opacity may then be None); layers="semantic"
    only the last two (rgb, radius, opacity may be None). pixel_threads: the per-pixel (GPU)
    kernels instead of the per-Gaussian CPU ones; default: per-pixel exactly on a GPU backend.
    """
    if layers not in LAYERS:
        raise ValueError(f"layers must be one of {LAYERS}, not {layers!r}")
    if means_cam.dtype not in _DTYPES:
        raise TypeError(f"means_cam must be float32 or float64, not {means_cam.dtype}")
    color, semantic = layers in ("both", "color"), layers in ("both", "semantic")
    if pixel_threads is None:
        pixel_threads = backend.info().arch != "cpu"
    need_app = any(t is not None and t.requires_grad
                   for t, on in ((rgb, color), (opacity, color), (sem, semantic),
                                 (sem_opacity, semantic)) if on)
    cfg = KernelConfig(dtype=_DTYPES[means_cam.dtype], gpu=bool(pixel_threads), color=color,
                       semantic=semantic, grad_appearance=need_app, tile=int(tile))
    outs = list(_Render.apply(cfg, int(width), int(height), means_cam, rgb, radius, opacity, sem,
                              sem_radius, sem_opacity, K))
    c = outs[:3] if color else [None] * 3
    s = outs[-2:] if semantic else [None] * 2
    return RenderOutput(*c, *s)
