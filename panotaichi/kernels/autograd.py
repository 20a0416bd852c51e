"""`render`: the torch.autograd.Function around the Taichi tile pipeline.

Forward and backward each run as one job on the Taichi owner thread (`backend.launch`), since
autograd may call backward from its own thread. Tensors reach the kernels contiguous, detached
and in the dtype of means_cam (float32, or float64 for gradcheck: a separate compiled set).

Pose gradients come from torch autograd through means_cam = R(q) m + t: no fused kernel. Measured
with tools/profile.py (pose_autograd_ms), that product and its backward cost 1.6-2.3 ms for the
76.8k Gaussians of a 320x240 first frame against 58-92 ms CPU for the colour-layer render and
its backward on the shared 2-core machine, so a fused pose kernel could save at most 2-4%.
Work that a call does not need is compiled out: the layer not rendered, and (when none of rgb,
opacity, sem, sem_opacity requires grad, as in tracking) the appearance gradients.
"""

from __future__ import annotations

import torch

from panotaichi import backend
from panotaichi.kernels.binning import bin_pairs, chunk_counts
from panotaichi.kernels.config import (
    BSTATE,
    F_ALPHA,
    F_C0,
    F_C2,
    F_DEPTH,
    F_T,
    FSTATE,
    GDATA,
    GOUT,
    LAYERS,
    NEAR,
    NOT_STOPPED,
    O_DC0,
    O_DC2,
    O_DOPACITY,
    O_DR2D,
    O_DU,
    O_DV,
    TILE,
    KernelConfig,
)
from panotaichi.kernels.project import cull_factor, project_kernels
from panotaichi.kernels.rasterize import cpu_schedule, raster_kernels
from panotaichi.types import RenderOutput

_DTYPES = {torch.float32: "f32", torch.float64: "f64"}


def project_and_bin(cfg: KernelConfig, means, radius, opacity, vals, k4, width, height):
    """Stages 1-2. means (N,3); radius, opacity (L,N); vals (L,N,3); k4 = (fx, fy, cx, cy).

    Returns (gdata (L,N,GDATA) records, rect (N,4), tile_start (T+1,), pairs (P,)).
    Owner thread only.
    """
    dev, dt = means.device, means.dtype
    n, n_layers = means.shape[0], radius.shape[0]
    tiles_x, tiles_y = -(-width // cfg.tile), -(-height // cfg.tile)
    # Every record is written by the kernel: empty, not zeros (zeroing cost 2 ms at 76.8k).
    gdata = torch.empty(n_layers, n, GDATA, dtype=dt, device=dev)
    rect = torch.empty(n, 4, dtype=torch.int32, device=dev)
    n_tiles = torch.empty(n, dtype=torch.int32, device=dev)
    counts, sched = chunk_counts(cfg, tiles_x * tiles_y, backend.info().threads, dev)
    if n:
        project_kernels(cfg)[0](
            means,
            radius,
            opacity,
            vals,
            cull_factor(opacity),
            *k4,
            width,
            height,
            tiles_x,
            *sched,
            gdata,
            rect,
            n_tiles,
            counts,
        )
    tile_start, pairs = bin_pairs(cfg, rect, n_tiles, means, counts, sched, tiles_x * tiles_y, tiles_x)
    if tile_start.numel() > 1 and int((tile_start[1:] - tile_start[:-1]).max()) >= NOT_STOPPED:
        raise ValueError(f"more than {int(NOT_STOPPED)} Gaussians in one tile")  # "last" is a float
    return gdata, rect, tile_start, pairs


def keep_tiles(tile_start, pairs, tiles):
    """The pair lists of the tiles where `tiles` (T,) bool is True; the others become empty.

    tile_start (T+1,) int32, pairs (P,) int32 as from bin_pairs. A tile with an empty list
    renders as empty space (T = 1, nothing accumulated) and adds no gradient."""
    counts = tile_start[1:] - tile_start[:-1]
    pair_tile = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts)
    kept = torch.where(tiles, counts, torch.zeros_like(counts))
    start = torch.zeros_like(tile_start)
    torch.cumsum(kept, 0, out=start[1:])
    return start, pairs[tiles[pair_tile]]


def _forward_job(cfg: KernelConfig, means, radius, opacity, vals, k4, width, height, tiles=None):
    """Stages 1-3; tiles (T,) bool or None (all). Returns (state (L,H,W,FSTATE), saved for
    backward)."""
    gdata, rect, tile_start, pairs = project_and_bin(cfg, means, radius, opacity, vals, k4, width, height)
    if tiles is not None:
        tile_start, pairs = keep_tiles(tile_start, pairs, tiles)
    # The records in pair order, (L,P,GDATA): the rasterizer then reads them one after another
    # (each CPU band and the backward walk a tile's list again) instead of one random
    # Gaussian id at a time.
    sorted_gdata = gdata.index_select(1, pairs.long())
    state = torch.empty(radius.shape[0], height, width, FSTATE, dtype=means.dtype, device=means.device)
    sched = cpu_schedule(cfg, tile_start.shape[0] - 1, backend.info().threads)
    raster_kernels(cfg)[0](
        tile_start, sorted_gdata, width, height, -(-width // cfg.tile), *sched, state.view(-1, FSTATE)
    )
    return state, (sorted_gdata, rect, tile_start, pairs, sched)


def _backward_job(cfg: KernelConfig, means, radius, k4, width, height, saved, state, g_vals, g_depth, g_alpha):
    """Stage 4 then the projection's backward. g_vals (L,H,W,3), g_depth (H,W) or None,
    g_alpha (L,H,W). Returns (g_means (N,3), g_radius (L,N), g_out (L,N,GOUT))."""
    sorted_gdata, rect, tile_start, pairs, sched = saved
    # The CPU path keeps per-pixel scratch; the GPU path keeps it in registers.
    scratch = state[..., F_T].numel() if not cfg.gpu else 1
    bstate = torch.empty(scratch, BSTATE, dtype=means.dtype, device=means.device)
    if g_depth is None:
        g_depth = torch.zeros(1, 1, dtype=means.dtype, device=means.device)
    g_out = torch.zeros(radius.shape[0], means.shape[0], GOUT, dtype=means.dtype, device=means.device)
    raster_kernels(cfg)[1](
        tile_start,
        pairs,
        sorted_gdata,
        width,
        height,
        -(-width // cfg.tile),
        *sched,
        state.view(-1, FSTATE),
        g_vals,
        g_alpha,
        g_depth,
        rect,
        bstate,
        g_out,
    )
    g_means = torch.zeros_like(means)
    g_radius = torch.zeros_like(radius)
    if means.shape[0]:
        project_kernels(cfg)[1](means, radius, k4[0], k4[1], g_out, g_means, g_radius)
    return g_means, g_radius, g_out


def _k_grad(means, radius, g_out):
    """(3,3) dL/dK from the screen-space gradients (u = fx x/z + cx, r2d = (fx+fy)/2 r/z).

    means (N,3); radius (L,N); g_out (L,N,GOUT)."""
    z = means[:, 2]
    ok = z > NEAR
    iz = torch.where(ok, 1.0 / torch.where(ok, z, torch.ones_like(z)), torch.zeros_like(z))
    gu, gv = g_out[..., O_DU].sum(0), g_out[..., O_DV].sum(0)
    gr = (g_out[..., O_DR2D] * radius * iz).sum() * 0.5
    gk = torch.zeros(3, 3, dtype=means.dtype, device=means.device)
    gk[0, 0] = (gu * means[:, 0] * iz).sum() + gr
    gk[1, 1] = (gv * means[:, 1] * iz).sum() + gr
    gk[0, 2] = gu.sum()
    gk[1, 2] = gv.sum()
    return gk


# What each field of RenderOutput is: its layer, and its part of the forward state (FSTATE).
_FIELDS = (
    ("color", "color", slice(F_C0, F_C2 + 1)),
    ("depth", "color", F_DEPTH),
    ("alpha", "color", F_ALPHA),
    ("semantic", "semantic", slice(F_C0, F_C2 + 1)),
    ("semantic_alpha", "semantic", F_ALPHA),
)
_N_ARGS = 4  # _Render's inputs before the tensors: cfg, width, height, tiles


def _outputs(cfg: KernelConfig) -> list[tuple[str, int, slice | int]]:
    """(field, layer slot, state part) of the fields a call renders, in RenderOutput order; slot 0
    is the colour layer when it is rendered, the last slot the semantic layer."""
    slot, on = {"color": 0, "semantic": int(cfg.color)}, {"color": cfg.color, "semantic": cfg.semantic}
    return [(name, slot[layer], part) for name, layer, part in _FIELDS if on[layer]]


class _Render(torch.autograd.Function):
    """Inputs after ctx: cfg, width, height, the tile mask (or None), then the eight tensors of
    `render` (None allowed for a layer that is not rendered). Outputs: the rendered fields only
    (`_outputs`), in RenderOutput order."""

    @staticmethod
    def forward(ctx, cfg, width, height, tiles, means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K):
        k4 = [float(x) for x in K.detach().cpu()[[0, 1, 0, 1], [0, 1, 2, 2]]]  # fx fy cx cy
        layers = ([(rgb, radius, opacity)] if cfg.color else []) + (
            [(sem, sem_radius, sem_opacity)] if cfg.semantic else []
        )
        dt = means.dtype

        def stack(i):  # (L,...) detached, contiguous, in the kernels' dtype; a view for L = 1
            parts = [lay[i].detach().to(dt) for lay in layers]
            return (parts[0][None] if len(parts) == 1 else torch.stack(parts)).contiguous()

        means_d = means.detach().contiguous()
        vals_l, radius_l, opac_l = stack(0), stack(1), stack(2)
        state, saved = backend.launch(_forward_job, cfg, means_d, radius_l, opac_l, vals_l, k4, width, height, tiles)
        ctx.cfg, ctx.k4, ctx.size, ctx.saved = cfg, k4, (width, height), saved
        ctx.dtypes = [
            None if t is None else t.dtype for t in (means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K)
        ]
        ctx.save_for_backward(means_d, radius_l, state)
        return tuple(state[slot, ..., part].contiguous() for _, slot, part in _outputs(cfg))

    @staticmethod
    def backward(ctx, *grads):
        cfg = ctx.cfg
        means, radius_l, state = ctx.saved_tensors
        n_layers, height, width = state.shape[:3]
        g_vals = means.new_zeros(n_layers, height, width, 3)
        g_alpha = means.new_zeros(n_layers, height, width)
        g_depth = None
        for (name, slot, _), g in zip(_outputs(cfg), grads):
            g = g.to(means.dtype)
            if name == "depth":
                g_depth = g.contiguous()
            elif name.endswith("alpha"):
                g_alpha[slot] = g
            else:
                g_vals[slot] = g
        g_means, g_radius, g_out = backend.launch(
            _backward_job,
            cfg,
            means,
            radius_l,
            ctx.k4,
            *ctx.size,
            ctx.saved,
            state,
            g_vals,
            g_depth,
            g_alpha,
        )
        g_v, g_opac = g_out[..., O_DC0 : O_DC2 + 1], g_out[..., O_DOPACITY]
        res = [None] * 8  # means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K
        res[0] = g_means
        if cfg.color:
            res[1:4] = [g_v[0], g_radius[0], g_opac[0]]
        if cfg.semantic:
            res[4:7] = [g_v[-1], g_radius[-1], g_opac[-1]]
        need = ctx.needs_input_grad[_N_ARGS:]
        if need[7]:
            res[7] = _k_grad(means, radius_l, g_out)
        res = [r.to(d) if (r is not None and n) else None for r, d, n in zip(res, ctx.dtypes, need)]
        return (None,) * _N_ARGS + tuple(res)


def _check(means_cam, per_gaussian: dict, K, width, height, tile) -> None:
    """ValueError/TypeError naming the argument whose shape or dtype does not fit."""
    if not (isinstance(means_cam, torch.Tensor) and means_cam.dim() == 2 and means_cam.shape[1] == 3):
        got = getattr(means_cam, "shape", means_cam)
        raise ValueError(f"means_cam must be a (N,3) tensor, not {got}")
    if means_cam.dtype not in _DTYPES:
        raise TypeError(f"means_cam must be float32 or float64, not {means_cam.dtype}")
    n = means_cam.shape[0]
    for name, (t, cols, used) in per_gaussian.items():
        if not used:
            continue
        want = (n, cols) if cols else (n,)
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != want:
            raise ValueError(f"{name} must have shape {want}, not {getattr(t, 'shape', t)}")
    # Geometry decides which tiles and pixels get written: a NaN there must not reach the
    # kernels' integer casts (fast math drops NaN checks), so it is refused here. One sum per
    # tensor and one sync: a finite total proves every value finite, and only a non-finite one
    # (an inf or NaN, or an overflow) pays for the exact per-tensor test that names the culprit.
    # isfinite().all() on each was 0.3 ms per render call, 3% of a SLAM frame.
    geometry = {
        name: per_gaussian[name][0]
        for name in ("radius", "opacity", "sem_radius", "sem_opacity")
        if per_gaussian[name][2]
    }
    geometry["means_cam"] = means_cam
    total = sum(t.detach().sum(dtype=torch.float64) for t in geometry.values())
    if not bool(torch.isfinite(total)):
        for name, t in geometry.items():
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} has non-finite values")
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be a (3,3) tensor, not {getattr(K, 'shape', K)}")
    k = K.detach()
    if not bool(torch.isfinite(k).all()) or float(k[0, 0]) <= 0 or float(k[1, 1]) <= 0:
        raise ValueError(f"K must be finite with positive focal lengths, not {k.tolist()}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"image size must be at least 1x1, not {width}x{height}")
    if not 1 <= int(tile) <= 32:  # tile*tile threads form one GPU block (at most 1024)
        raise ValueError(f"tile must be in 1..32, not {tile}")


def render(
    means_cam,
    rgb,
    radius,
    opacity,
    sem,
    sem_radius,
    sem_opacity,
    K,
    width,
    height,
    *,
    layers: str = "both",
    tile: int = TILE,
    pixel_threads: bool | None = None,
    tiles: torch.Tensor | None = None,
) -> RenderOutput:
    """Splat N Gaussians into a width x height image; differentiable in every float input.

    means_cam (N,3) camera-frame centres, OpenCV axes; rgb (N,3); radius (N,); opacity (N,);
    sem (N,3); sem_radius (N,); sem_opacity (N,); K (3,3); activated values, not logits.
    Returns RenderOutput: color (H,W,3), depth (H,W), alpha (H,W), semantic (H,W,3),
    semantic_alpha (H,W). layers="color" renders (and differentiates) only the first three and
    leaves the others None (sem, sem_radius, sem_opacity may then be None); layers="semantic"
    only the last two (rgb, radius, opacity may be None). pixel_threads: the per-pixel (GPU)
    kernels instead of the per-Gaussian CPU ones; default: per-pixel exactly on a GPU backend.
    tiles (ceil(H/tile), ceil(W/tile)) bool: render only these tiles, exactly as a full render
    would; the pixels of the others come out empty (values 0, alpha 0) and take no gradient.
    """
    if layers not in LAYERS:
        raise ValueError(f"layers must be one of {LAYERS}, not {layers!r}")
    color, semantic = layers in ("both", "color"), layers in ("both", "semantic")
    _check(
        means_cam,
        {
            "rgb": (rgb, 3, color),
            "radius": (radius, 0, color),
            "opacity": (opacity, 0, color),
            "sem": (sem, 3, semantic),
            "sem_radius": (sem_radius, 0, semantic),
            "sem_opacity": (sem_opacity, 0, semantic),
        },
        K,
        width,
        height,
        tile,
    )
    if tiles is not None:
        shape = (-(-int(height) // int(tile)), -(-int(width) // int(tile)))
        if not isinstance(tiles, torch.Tensor) or tiles.dtype != torch.bool or tuple(tiles.shape) != shape:
            raise ValueError(f"tiles must be a bool tensor of shape {shape}, not {getattr(tiles, 'shape', tiles)}")
        tiles = tiles.reshape(-1).to(means_cam.device)
    if pixel_threads is None:
        pixel_threads = backend.info().arch != "cpu"
    need_app = any(
        t is not None and t.requires_grad
        for t, on in ((rgb, color), (opacity, color), (sem, semantic), (sem_opacity, semantic))
        if on
    )
    cfg = KernelConfig(
        dtype=_DTYPES[means_cam.dtype],
        gpu=bool(pixel_threads),
        color=color,
        semantic=semantic,
        grad_appearance=need_app,
        tile=int(tile),
    )
    outs = _Render.apply(
        cfg, int(width), int(height), tiles, means_cam, rgb, radius, opacity, sem, sem_radius, sem_opacity, K
    )
    rendered = {name: out for (name, _, _), out in zip(_outputs(cfg), outs)}
    return RenderOutput(*(rendered.get(name) for name in RenderOutput._fields))
