"""Stage 1: project camera-frame Gaussians to the screen (forward) and pull gradients back.

Layer slots: the rendered layers are stacked on a leading axis L (1 or 2): slot 0 is the colour
layer when it is rendered, the last slot the semantic layer when it is rendered. Both layers share
the centre (u, v, z); each has its own screen radius, opacity and exact culling radius.
"""


import functools

import taichi as ti

from panotaichi.kernels.config import (ALPHA_MIN, CULL_MARGIN, CULL_PAD, LOG_255, NEAR,
                                       KernelConfig)


def real_type(cfg: KernelConfig):
    return ti.f32 if cfg.dtype == "f32" else ti.f64


@functools.lru_cache(maxsize=None)
def project_kernels(cfg: KernelConfig):
    """(forward, backward) projection kernels compiled for `cfg`."""
    real = real_type(cfg)
    arr1 = ti.types.ndarray(dtype=real, ndim=1)
    arr2 = ti.types.ndarray(dtype=real, ndim=2)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    iarr2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    n_layers = int(cfg.color) + int(cfg.semantic)
    tile = cfg.tile

    @ti.kernel
    def forward(means: arr2,  # (N,3) camera-frame centres
                radius: arr2,  # (L,N) world radii per layer
                opacity: arr2,  # (L,N) opacities per layer
                fx: real, fy: real, cx: real, cy: real, width: ti.i32, height: ti.i32,
                tiles_x: ti.i32,
                uvz: arr2,  # out (N,3) screen centre and depth
                r2d: arr2,  # out (L,N) screen radius per layer
                cull: arr2,  # out (L,N) exact culling radius per layer (0 = layer invisible)
                rect: iarr2,  # out (N,4) tile rectangle tx0, ty0, tx1, ty1 (exclusive ends)
                tile_counts: iarr1):  # in/out (T,) zeroed: Gaussians per tile (histogram)
        f = 0.5 * (fx + fy)
        for i in range(means.shape[0]):
            z = means[i, 2]
            u = fx * means[i, 0] / z + cx
            v = fy * means[i, 1] / z + cy
            uvz[i, 0] = u
            uvz[i, 1] = v
            uvz[i, 2] = z
            reach = ti.cast(0.0, real)
            for l in ti.static(range(n_layers)):
                rs = f * radius[l, i] / z
                r2d[l, i] = rs
                o = opacity[l, i]
                c = ti.cast(0.0, real)
                # alpha = min(0.99, o e^{-d^2/2r^2}) >= 1/255  <=>  d^2 <= 2 r^2 ln(255 o).
                if z > NEAR and o >= ALPHA_MIN and rs > 0:
                    lg = ti.log(o) + LOG_255
                    c = rs * ti.sqrt(2.0 * ti.max(lg, 0.0)) * (1.0 + CULL_MARGIN) + CULL_PAD
                cull[l, i] = c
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
            rect[i, 0] = tx0
            rect[i, 1] = ty0
            rect[i, 2] = tx1
            rect[i, 3] = ty1
            for ty in range(ty0, ty1):
                for tx in range(tx0, tx1):
                    ti.atomic_add(tile_counts[ty * tiles_x + tx], 1)

    @ti.kernel
    def backward(means: arr2,  # (N,3)
                 radius: arr2,  # (L,N)
                 fx: real, fy: real,
                 g_uvz: arr2,  # (N,3) dL/du, dL/dv, dL/dz through the depth output
                 g_r2d: arr2,  # (L,N) dL/dr2d
                 g_means: arr2,  # out (N,3)
                 g_radius: arr2):  # out (L,N)
        f = 0.5 * (fx + fy)
        for i in range(means.shape[0]):
            z = means[i, 2]
            if z > NEAR:  # culled Gaussians have zero gradients; skip their 1/z
                iz = 1.0 / z
                gu, gv = g_uvz[i, 0], g_uvz[i, 1]
                gz = g_uvz[i, 2] - (gu * fx * means[i, 0] + gv * fy * means[i, 1]) * iz * iz
                for l in ti.static(range(n_layers)):
                    g_radius[l, i] = g_r2d[l, i] * f * iz
                    gz -= g_r2d[l, i] * f * radius[l, i] * iz * iz
                g_means[i, 0] = gu * fx * iz
                g_means[i, 1] = gv * fy * iz
                g_means[i, 2] = gz

    return forward, backward
