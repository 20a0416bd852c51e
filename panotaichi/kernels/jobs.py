"""The stages chained on the Taichi owner thread: one forward job and one backward job per render.

forward_job: project (project.py) -> bin (binning.py) -> keep the asked tiles (`keep_tiles`) ->
rasterize (raster_forward.py). backward_job: rasterize back (raster_backward.py) -> project back.
Each runs whole inside one `backend.launch`; the tensors arrive contiguous, detached and in the
kernels' dtype, stacked per layer slot (L = 1 or 2, see project.py).
"""

from __future__ import annotations

import torch

from panotaichi import backend
from panotaichi.kernels.binning import bin_pairs, chunk_counts
from panotaichi.kernels.config import FSTATE, GDATA, GOUT, NOT_STOPPED, KernelConfig
from panotaichi.kernels.project import cull_factor, project_kernels
from panotaichi.kernels.raster_backward import backward_kernel
from panotaichi.kernels.raster_common import cpu_schedule
from panotaichi.kernels.raster_forward import forward_kernel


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
    kept = torch.where(tiles, counts, torch.zeros_like(counts))
    start = torch.zeros_like(tile_start)
    torch.cumsum(kept, 0, out=start[1:])
    total = int(start[-1])
    # A kept pair's old position is its new one plus its tile's shift: work in the kept pairs
    # only, not a tile id per pair of the whole list (0.4 against 2.4-8 ms at 150k pairs).
    shift = torch.repeat_interleave((tile_start[:-1] - start[:-1]).long(), kept.long(), output_size=total)
    return start, pairs[shift + torch.arange(total, device=pairs.device)]


def forward_job(cfg: KernelConfig, means, radius, opacity, vals, k4, width, height, tiles=None):
    """Stages 1-3; tiles (T,) bool or None (all). Returns (state (L,H,W,FSTATE), saved for
    backward_job)."""
    gdata, rect, tile_start, pairs = project_and_bin(cfg, means, radius, opacity, vals, k4, width, height)
    if tiles is not None:
        tile_start, pairs = keep_tiles(tile_start, pairs, tiles)
    # The records in pair order, (L,P,GDATA): the rasterizer then reads them one after another
    # (each CPU band and the backward walk a tile's list again) instead of one random
    # Gaussian id at a time.
    sorted_gdata = gdata.index_select(1, pairs.long())
    state = torch.empty(radius.shape[0], height, width, FSTATE, dtype=means.dtype, device=means.device)
    sched = cpu_schedule(cfg, tile_start.shape[0] - 1, backend.info().threads)
    forward_kernel(cfg)(tile_start, sorted_gdata, width, height, -(-width // cfg.tile), *sched, state.view(-1, FSTATE))
    return state, (sorted_gdata, rect, tile_start, pairs, sched)


def backward_job(cfg: KernelConfig, means, radius, k4, width, height, saved, state, g_vals, g_depth, g_alpha):
    """Stage 3 backward, then the projection's. saved: forward_job's; g_vals (L,H,W,3), g_depth
    (H,W) or None, g_alpha (L,H,W). Returns (g_means (N,3), g_radius (L,N), g_out (L,N,GOUT))."""
    sorted_gdata, rect, tile_start, pairs, sched = saved
    if g_depth is None:
        g_depth = torch.zeros(1, 1, dtype=means.dtype, device=means.device)
    g_out = torch.zeros(radius.shape[0], means.shape[0], GOUT, dtype=means.dtype, device=means.device)
    backward_kernel(cfg)(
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
        g_out,
    )
    g_means = torch.zeros_like(means)
    g_radius = torch.zeros_like(radius)
    if means.shape[0]:
        project_kernels(cfg)[1](means, radius, k4[0], k4[1], g_out, g_means, g_radius)
    return g_means, g_radius, g_out
