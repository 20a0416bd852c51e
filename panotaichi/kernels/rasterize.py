"""Stages 3-4: rasterize the sorted tile lists (forward) and back-propagate through them.

Two paths from one source, chosen by `ti.static(cfg.gpu)`:
- CPU (Taichi's outermost loop is the only parallel one): one task per tile that walks the tile's
  Gaussians front to back and touches only the pixels inside each one's exact culling disc. A
  per-pixel loop over the whole list evaluates ~14x more exponentials than contribute for the
  one-pixel Gaussians of a SLAM map. Backward walks back to front, sums each Gaussian's gradients
  over the tile's pixels locally and does one atomic add per Gaussian and tile.
- GPU: one thread per pixel, one block per tile, each thread walks its tile's list (front to back
  with early exit; backward back to front from its last contributor) with atomics per pair.
  Compile-clean by construction; it also runs on the CPU backend, which is how the tests check it.

Layer slots l in range(L): see project.py. Slot 0 of the colour layer also renders depth.
Per-pixel state kept for backward: t_final (T after the last contributor) and last (index into
`pairs` of the Gaussian the pixel stopped before, or the tile's end).
"""


import functools

import taichi as ti

from panotaichi.kernels.config import ALPHA_MAX, ALPHA_MIN, T_MIN, KernelConfig
from panotaichi.kernels.project import real_type


@ti.func
def _row_span(lo, hi, c, reach):
    """Integer range [a, b] of pixel indices within `reach` of `c`, clipped to [lo, hi)."""
    a = ti.cast(ti.ceil(ti.max(c - reach, lo - 1.0)), ti.i32)
    b = ti.cast(ti.floor(ti.min(c + reach, hi + 0.0)), ti.i32)
    return ti.max(a, lo), ti.min(b, hi - 1)


@functools.lru_cache(maxsize=None)
def raster_kernels(cfg: KernelConfig):
    """(forward, backward) rasterization kernels compiled for `cfg`."""
    real = real_type(cfg)
    arr1 = ti.types.ndarray(dtype=real, ndim=1)
    arr2 = ti.types.ndarray(dtype=real, ndim=2)
    arr3 = ti.types.ndarray(dtype=real, ndim=3)
    arr4 = ti.types.ndarray(dtype=real, ndim=4)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    iarr3 = ti.types.ndarray(dtype=ti.i32, ndim=3)
    n_layers = int(cfg.color) + int(cfg.semantic)
    has_depth = cfg.color  # slot 0 is the colour layer exactly when it is rendered
    tile, gpu, appearance = cfg.tile, cfg.gpu, cfg.grad_appearance
    block = tile * tile

    @ti.func
    def alpha_at(dx, dy, inv, o):
        """(e, o*e, alpha) of a pair: e = exp(-d^2 inv), inv = 1/(2 r2d^2)."""
        e = ti.exp(-(dx * dx + dy * dy) * inv)
        return e, o * e, ti.min(ALPHA_MAX, o * e)

    @ti.kernel
    def forward(tile_start: iarr1,  # (T+1,) pair range of each tile
                pairs: iarr1,  # (P,) Gaussian ids sorted by (tile, depth)
                uvz: arr2,  # (N,3)
                r2d: arr2,  # (L,N)
                cull: arr2,  # (L,N)
                opac: arr2,  # (L,N)
                vals: arr3,  # (L,N,3) rgb / sem
                width: ti.i32, height: ti.i32, tiles_x: ti.i32,
                out_vals: arr4,  # out (L,H,W,3) zeroed
                out_depth: arr2,  # out (H,W) zeroed (colour layer only)
                out_alpha: arr3,  # out (L,H,W) zeroed
                t_final: arr3,  # out (L,H,W)
                last: iarr3):  # out (L,H,W) i32
        if ti.static(not gpu):
            for t in range(tile_start.shape[0] - 1):
                x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
                x1, y1 = ti.min(x0 + tile, width), ti.min(y0 + tile, height)
                start, end = tile_start[t], tile_start[t + 1]
                for l in ti.static(range(n_layers)):
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        t_final[l, py, px] = 1.0
                        last[l, py, px] = end
                for k in range(start, end):
                    g = pairs[k]
                    u, v, z = uvz[g, 0], uvz[g, 1], uvz[g, 2]
                    for l in ti.static(range(n_layers)):
                        reach = cull[l, g]
                        if reach > 0:
                            inv = 0.5 / (r2d[l, g] * r2d[l, g])
                            o = opac[l, g]
                            ry0, ry1 = _row_span(y0, y1, v, reach)
                            for py in range(ry0, ry1 + 1):
                                dy = py - v
                                rem = reach * reach - dy * dy
                                if rem >= 0:
                                    rx0, rx1 = _row_span(x0, x1, u, ti.sqrt(rem))
                                    for px in range(rx0, rx1 + 1):
                                        if k < last[l, py, px]:
                                            _, _, a = alpha_at(px - u, dy, inv, o)
                                            if a >= ALPHA_MIN:
                                                tt = t_final[l, py, px]
                                                tn = tt * (1.0 - a)
                                                if tn < T_MIN:
                                                    last[l, py, px] = k
                                                else:
                                                    w = a * tt
                                                    for c in ti.static(range(3)):
                                                        out_vals[l, py, px, c] += vals[l, g, c] * w
                                                    if ti.static(l == 0 and has_depth):
                                                        out_depth[py, px] += z * w
                                                    out_alpha[l, py, px] += w
                                                    t_final[l, py, px] = tn
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, j = idx // block, idx % block
                px = (t % tiles_x) * tile + j % tile
                py = (t // tiles_x) * tile + j // tile
                if px < width and py < height:
                    start, end = tile_start[t], tile_start[t + 1]
                    for l in ti.static(range(n_layers)):
                        tt = ti.cast(1.0, real)
                        acc = ti.Vector([0.0, 0.0, 0.0], dt=real)
                        acc_d, acc_a = ti.cast(0.0, real), ti.cast(0.0, real)
                        stop = end
                        for k in range(start, end):
                            g = pairs[k]
                            if cull[l, g] > 0:
                                inv = 0.5 / (r2d[l, g] * r2d[l, g])
                                _, _, a = alpha_at(px - uvz[g, 0], py - uvz[g, 1], inv,
                                                   opac[l, g])
                                if a >= ALPHA_MIN:
                                    tn = tt * (1.0 - a)
                                    if tn < T_MIN:
                                        stop = k
                                        break
                                    w = a * tt
                                    for c in ti.static(range(3)):
                                        acc[c] += vals[l, g, c] * w
                                    acc_d += uvz[g, 2] * w
                                    acc_a += w
                                    tt = tn
                        for c in ti.static(range(3)):
                            out_vals[l, py, px, c] = acc[c]
                        if ti.static(l == 0 and has_depth):
                            out_depth[py, px] = acc_d
                        out_alpha[l, py, px] = acc_a
                        t_final[l, py, px] = tt
                        last[l, py, px] = stop

    @ti.kernel
    def backward(tile_start: iarr1,  # (T+1,)
                 pairs: iarr1,  # (P,)
                 uvz: arr2,  # (N,3)
                 r2d: arr2,  # (L,N)
                 cull: arr2,  # (L,N)
                 opac: arr2,  # (L,N)
                 vals: arr3,  # (L,N,3)
                 width: ti.i32, height: ti.i32, tiles_x: ti.i32,
                 t_final: arr3,  # (L,H,W) from forward
                 last: iarr3,  # (L,H,W) from forward
                 g_out_vals: arr4,  # (L,H,W,3) dL/d rendered values
                 g_out_depth: arr2,  # (H,W)
                 g_out_alpha: arr3,  # (L,H,W)
                 t_cur: arr3,  # scratch (L,H,W): T behind the Gaussian being visited
                 g_suffix: arr3,  # scratch (L,H,W): sum over later Gaussians of (g.c) a T
                 g_uvz: arr2,  # out (N,3) zeroed: dL/du, dL/dv, dL/dz (depth output)
                 g_r2d: arr2,  # out (L,N) zeroed
                 g_opac: arr2,  # out (L,N) zeroed
                 g_vals: arr3):  # out (L,N,3) zeroed
        if ti.static(not gpu):
            for t in range(tile_start.shape[0] - 1):
                x0, y0 = (t % tiles_x) * tile, (t // tiles_x) * tile
                x1, y1 = ti.min(x0 + tile, width), ti.min(y0 + tile, height)
                start, end = tile_start[t], tile_start[t + 1]
                for l in ti.static(range(n_layers)):
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        t_cur[l, py, px] = t_final[l, py, px]
                        g_suffix[l, py, px] = 0.0
                for kk in range(end - start):
                    k = end - 1 - kk  # back to front
                    g = pairs[k]
                    u, v, z = uvz[g, 0], uvz[g, 1], uvz[g, 2]
                    gu, gv, gz = ti.cast(0.0, real), ti.cast(0.0, real), ti.cast(0.0, real)
                    for l in ti.static(range(n_layers)):
                        reach = cull[l, g]
                        if reach > 0:
                            r = r2d[l, g]
                            inv = 0.5 / (r * r)
                            o = opac[l, g]
                            col = ti.Vector([vals[l, g, 0], vals[l, g, 1], vals[l, g, 2]])
                            d_col = ti.Vector([0.0, 0.0, 0.0], dt=real)
                            d_o, d_r = ti.cast(0.0, real), ti.cast(0.0, real)
                            ry0, ry1 = _row_span(y0, y1, v, reach)
                            for py in range(ry0, ry1 + 1):
                                dy = py - v
                                rem = reach * reach - dy * dy
                                if rem >= 0:
                                    rx0, rx1 = _row_span(x0, x1, u, ti.sqrt(rem))
                                    for px in range(rx0, rx1 + 1):
                                        if k < last[l, py, px]:
                                            dx = px - u
                                            e, oe, a = alpha_at(dx, dy, inv, o)
                                            if a >= ALPHA_MIN:
                                                gvec = ti.Vector([g_out_vals[l, py, px, 0],
                                                                  g_out_vals[l, py, px, 1],
                                                                  g_out_vals[l, py, px, 2]])
                                                tt = t_cur[l, py, px] / (1.0 - a)
                                                w = a * tt
                                                gc = gvec.dot(col) + g_out_alpha[l, py, px]
                                                if ti.static(l == 0 and has_depth):
                                                    gd = g_out_depth[py, px]
                                                    gc += gd * z
                                                    gz += gd * w
                                                if ti.static(appearance):
                                                    d_col += gvec * w
                                                suf = g_suffix[l, py, px]
                                                d_a = tt * gc - suf / (1.0 - a)
                                                g_suffix[l, py, px] = suf + gc * w
                                                t_cur[l, py, px] = tt
                                                if oe < ALPHA_MAX:  # clamped alpha: no gradient
                                                    if ti.static(appearance):
                                                        d_o += d_a * e
                                                    q = d_a * a * 2.0 * inv  # dL/d(-d^2 inv), x2inv
                                                    gu += q * dx
                                                    gv += q * dy
                                                    d_r += q * (dx * dx + dy * dy) / r
                            ti.atomic_add(g_r2d[l, g], d_r)
                            if ti.static(appearance):
                                ti.atomic_add(g_opac[l, g], d_o)
                                for c in ti.static(range(3)):
                                    ti.atomic_add(g_vals[l, g, c], d_col[c])
                    ti.atomic_add(g_uvz[g, 0], gu)
                    ti.atomic_add(g_uvz[g, 1], gv)
                    ti.atomic_add(g_uvz[g, 2], gz)
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, j = idx // block, idx % block
                px = (t % tiles_x) * tile + j % tile
                py = (t // tiles_x) * tile + j // tile
                if px < width and py < height:
                    start = tile_start[t]
                    for l in ti.static(range(n_layers)):
                        tt = t_final[l, py, px]
                        suf = ti.cast(0.0, real)
                        gvec = ti.Vector([g_out_vals[l, py, px, 0], g_out_vals[l, py, px, 1],
                                          g_out_vals[l, py, px, 2]])
                        g_a = g_out_alpha[l, py, px]
                        gd = ti.cast(0.0, real)
                        if ti.static(l == 0 and has_depth):
                            gd = g_out_depth[py, px]
                        stop = last[l, py, px]
                        for kk in range(stop - start):
                            k = stop - 1 - kk  # back to front from the last contributor
                            g = pairs[k]
                            if cull[l, g] > 0:
                                r = r2d[l, g]
                                inv = 0.5 / (r * r)
                                dx, dy = px - uvz[g, 0], py - uvz[g, 1]
                                e, oe, a = alpha_at(dx, dy, inv, opac[l, g])
                                if a >= ALPHA_MIN:
                                    col = ti.Vector([vals[l, g, 0], vals[l, g, 1], vals[l, g, 2]])
                                    tt = tt / (1.0 - a)
                                    w = a * tt
                                    gc = gvec.dot(col) + g_a + gd * uvz[g, 2]
                                    if ti.static(l == 0 and has_depth):
                                        ti.atomic_add(g_uvz[g, 2], gd * w)
                                    if ti.static(appearance):
                                        for c in ti.static(range(3)):
                                            ti.atomic_add(g_vals[l, g, c], gvec[c] * w)
                                    d_a = tt * gc - suf / (1.0 - a)
                                    suf += gc * w
                                    if oe < ALPHA_MAX:
                                        if ti.static(appearance):
                                            ti.atomic_add(g_opac[l, g], d_a * e)
                                        q = d_a * a * 2.0 * inv
                                        ti.atomic_add(g_uvz[g, 0], q * dx)
                                        ti.atomic_add(g_uvz[g, 1], q * dy)
                                        ti.atomic_add(g_r2d[l, g], q * (dx * dx + dy * dy) / r)

    return forward, backward
