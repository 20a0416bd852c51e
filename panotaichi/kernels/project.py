"""Stage 1: project camera-frame Gaussians to the screen (forward) and pull gradients back.

Layer slots: the rendered layers are stacked on a leading axis L (1 or 2): slot 0 is the colour
layer when it is rendered, the last slot the semantic layer when it is rendered. Both layers share
the centre (u, v, z); each has its own screen radius, opacity, values and exact culling radius,
all packed into one record per layer and Gaussian for the rasterizer.
"""

import functools

import taichi as ti
import torch

from panotaichi.kernels.config import ALPHA_MIN, CULL_MARGIN, CULL_PAD, GDATA, GOUT, LOG_255, NEAR, KernelConfig
from panotaichi.kernels.tasks import chunk_range, task_of


def cull_factor(opacity: torch.Tensor) -> torch.Tensor:
    """(L,N) sqrt(2 ln(255 o)) grown by CULL_MARGIN: the culling radius per pixel of screen
    radius, 0 where o <= 1/255. opacity (L,N).

    alpha = min(0.99, o e^{-d^2/2r^2}) >= 1/255  <=>  d^2 <= 2 r^2 ln(255 o). Computed here in
    torch, vectorised, because its logf call per layer and Gaussian was half of the projection
    kernel's time on the CPU (76.8k Gaussians, two layers: 2.1 vs 1.0 ms).
    """
    return opacity.log().add_(LOG_255).clamp_(min=0.0).mul_(2.0).sqrt_().mul_(1.0 + CULL_MARGIN)


def real_type(cfg: KernelConfig):
    return ti.f32 if cfg.dtype == "f32" else ti.f64


@functools.lru_cache(maxsize=None)
def project_kernels(cfg: KernelConfig):
    """(forward, backward) projection kernels compiled for `cfg`."""
    real = real_type(cfg)
    arr2 = ti.types.ndarray(dtype=real, ndim=2)
    v3arr1 = ti.types.ndarray(dtype=ti.types.vector(3, real), ndim=1)
    v3arr2 = ti.types.ndarray(dtype=ti.types.vector(3, real), ndim=2)
    # Per-Gaussian records are vectors: one ndarray access per record instead of one per scalar
    # (each scalar ndarray access re-derives its address; measured 10x slower in inner loops).
    gvec = ti.types.ndarray(dtype=ti.types.vector(GDATA, real), ndim=2)
    ovec = ti.types.ndarray(dtype=ti.types.vector(GOUT, real), ndim=2)
    ivec4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    n_layers = int(cfg.color) + int(cfg.semantic)
    tile = cfg.tile

    @ti.func
    def project_one(
        i,
        means: ti.template(),
        radius: ti.template(),
        opacity: ti.template(),
        vals: ti.template(),
        cull: ti.template(),
        fx,
        fy,
        cx,
        cy,
        width,
        height,
        gdata: ti.template(),
    ):
        """Writes Gaussian i's records; returns its tile rectangle (empty when culled)."""
        f = 0.5 * (fx + fy)
        m = means[i]
        z = m[2]
        u = fx * m[0] / z + cx
        v = fy * m[1] / z + cy
        reach = ti.cast(0.0, real)
        for l in ti.static(range(n_layers)):
            rs = f * radius[l, i] / z
            o = opacity[l, i]
            c = ti.cast(0.0, real)
            if z > NEAR and o >= ALPHA_MIN and rs > 0:
                c = rs * cull[l, i] + CULL_PAD
            col = vals[l, i]
            gdata[l, i] = ti.Vector([u, v, z, rs, c, o, col[0], col[1], col[2]], dt=real)
            reach = ti.max(reach, c)
        tx0, ty0, tx1, ty1 = 0, 0, 0, 0
        if reach > 0:
            # Clamp in float before casting so that far-off or huge Gaussians cannot overflow.
            c0 = ti.cast(ti.ceil(ti.max(u - reach, -1.0)), ti.i32)
            c1 = ti.cast(ti.floor(ti.min(u + reach, ti.cast(width, real))), ti.i32)
            r0 = ti.cast(ti.ceil(ti.max(v - reach, -1.0)), ti.i32)
            r1 = ti.cast(ti.floor(ti.min(v + reach, ti.cast(height, real))), ti.i32)
            c0, r0 = ti.max(c0, 0), ti.max(r0, 0)
            c1, r1 = ti.min(c1, width - 1), ti.min(r1, height - 1)
            if c0 <= c1 and r0 <= r1:
                tx0, tx1 = c0 // tile, c1 // tile + 1
                ty0, ty1 = r0 // tile, r1 // tile + 1
        return ti.Vector([tx0, ty0, tx1, ty1])

    @ti.kernel
    def forward(
        means: v3arr1,  # (N,3) camera-frame centres
        radius: arr2,  # (L,N) world radii per layer
        opacity: arr2,  # (L,N) opacities per layer
        vals: v3arr2,  # (L,N,3) rgb / sem per layer
        cull: arr2,  # (L,N) cull_factor(opacity)
        fx: real,
        fy: real,
        cx: real,
        cy: real,
        width: ti.i32,
        height: ti.i32,
        tiles_x: ti.i32,
        n_chunks: ti.i32,  # CPU: BIN_CHUNKS
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # CPU: tasks.spread
        gdata: gvec,  # out (L,N) records u, v, z, r2d, cull, o, c0, c1, c2
        rect: ivec4,  # out (N,4) tile rectangle tx0, ty0, tx1, ty1 (exclusive ends)
        n_tiles: iarr1,  # out (N,) tiles in the rectangle (0: culled)
        counts: iarr1,
    ):  # CPU: out (C*T,) zeroed, pairs per chunk and tile (binning.py)
        if ti.static(cfg.gpu):
            for i in range(means.shape[0]):
                rc = project_one(i, means, radius, opacity, vals, cull, fx, fy, cx, cy, width, height, gdata)
                rect[i] = rc
                n_tiles[i] = (rc[2] - rc[0]) * (rc[3] - rc[1])
        else:
            # The first pass of binning's counting sort rides along: each chunk of consecutive
            # Gaussians counts its pairs per tile while the rectangles are in registers (a
            # separate pass over them cost 0.5 ms at 320x240).
            n = means.shape[0]
            n_tiles_total = counts.shape[0] // n_chunks
            for it in range(iterations):  # one chunk per CPU task, interleaved (tasks.py)
                c = task_of(it, chunk, threads)
                lo, hi = chunk_range(c, n, n_chunks)
                for i in range(lo, hi):
                    rc = project_one(i, means, radius, opacity, vals, cull, fx, fy, cx, cy, width, height, gdata)
                    rect[i] = rc
                    n_tiles[i] = (rc[2] - rc[0]) * (rc[3] - rc[1])
                    for ty in range(rc[1], rc[3]):
                        for tx in range(rc[0], rc[2]):
                            t = c * n_tiles_total + ty * tiles_x + tx
                            counts[t] = counts[t] + 1  # chunk-private: no atomic needed

    @ti.kernel
    def backward(
        means: v3arr1,  # (N,3)
        radius: arr2,  # (L,N)
        fx: real,
        fy: real,
        g_out: ovec,  # (L,N) screen-space grads du, dv, dz, dr2d, do, dc0, dc1, dc2
        g_means: v3arr1,  # out (N,3) zeroed
        g_radius: arr2,
    ):  # out (L,N) zeroed
        f = 0.5 * (fx + fy)
        for i in range(means.shape[0]):
            m = means[i]
            z = m[2]
            if z > NEAR:  # culled Gaussians have zero gradients; skip their 1/z
                iz = 1.0 / z
                gu, gv, gz = ti.cast(0.0, real), ti.cast(0.0, real), ti.cast(0.0, real)
                for l in ti.static(range(n_layers)):
                    gl = g_out[l, i]
                    gu += gl[0]
                    gv += gl[1]
                    gz += gl[2] - gl[3] * f * radius[l, i] * iz * iz
                    g_radius[l, i] = gl[3] * f * iz
                gz -= (gu * fx * m[0] + gv * fy * m[1]) * iz * iz
                g_means[i] = ti.Vector([gu * fx * iz, gv * fy * iz, gz], dt=real)

    return forward, backward
