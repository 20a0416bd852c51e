"""Stage 3 backward: walk each tile's Gaussians back to front and collect their gradients.

From the forward's final state (config.FSTATE) and the output gradients, each pixel gets a
backward state (config.BSTATE: T, the suffix sum of the later Gaussians, its output grads,
last) that every pair in front of its stop updates in reverse order (`pair_grad`), which also
adds the pair's share to its Gaussian's screen-space gradient record (config.GOUT).
CPU path: a task sums each Gaussian's gradients over its band's pixels locally (`band_grads`)
and adds them once per Gaussian and band (`store_grads`). GPU path: a thread walks its pixel's
list back to front from its last contributor, with atomics per pair. Layout: raster_common.py.
The per-Gaussian records arrive in pair order, as in the forward; the Gaussian ids (`pairs`)
say where to add each gradient.
"""

import functools

import taichi as ti

from panotaichi.kernels.config import ALPHA_MAX, ALPHA_MIN, B_DALPHA, B_DC0, B_DC1, B_DC2, B_DDEPTH, B_LAST
from panotaichi.kernels.config import B_SUFFIX, B_T, BSTATE, F_LAST, F_T, FSTATE, GDATA, GOUT, LANES, R_X0, R_X1
from panotaichi.kernels.config import G_C0, G_C1, G_C2, G_CULL, G_OPACITY, G_R2D, G_U, G_V, G_Z, R_Y0, R_Y1
from panotaichi.kernels.config import O_DC0, O_DC1, O_DC2, O_DOPACITY, O_DR2D, O_DU, O_DV, O_DZ, KernelConfig
from panotaichi.kernels.project import real_type
from panotaichi.kernels.raster_common import box, n_layers, pixel_row, raster_funcs, row_span, touches_rows
from panotaichi.kernels.tasks import task_of


@functools.lru_cache(maxsize=None)
def backward_kernel(cfg: KernelConfig):
    """The backward rasterization kernel compiled for `cfg`."""
    real = real_type(cfg)
    gvec = ti.types.ndarray(dtype=ti.types.vector(GDATA, real), ndim=2)
    ovec = ti.types.ndarray(dtype=ti.types.vector(GOUT, real), ndim=2)
    fvec = ti.types.ndarray(dtype=ti.types.vector(FSTATE, real), ndim=1)
    arr2, arr3 = ti.types.ndarray(dtype=real, ndim=2), ti.types.ndarray(dtype=real, ndim=3)
    v3arr3 = ti.types.ndarray(dtype=ti.types.vector(3, real), ndim=3)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    ivec4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)
    layers, rf, block = n_layers(cfg), raster_funcs(cfg), cfg.tile * cfg.tile
    has_depth = cfg.color  # slot 0 is the colour layer exactly when it is rendered
    appearance = cfg.grad_appearance

    def live_grads(l):
        """The g_out components layer slot l can make nonzero: du, dv, dr2d always; dz where the
        layer renders depth; do and the values with appearance gradients. A float atomic add is
        a compare-and-swap loop on the CPU, so the others (zero) are not added."""
        comps = [O_DU, O_DV, O_DR2D] + ([O_DZ] if l == 0 and has_depth else [])
        return comps + ([O_DOPACITY, O_DC0, O_DC1, O_DC2] if appearance else [])

    @ti.func
    def pair_grad(bs, gd, e, oe, a, dx, dy, ok, depth: ti.template()):
        """One pair's backward, without a branch (the CPU path runs it on vector lanes): the pixel
        state bs (T, suffix) after it and the pair's share of the Gaussian's gradient record
        (du, dv, dz, dr2d, do, dc0..2); where ok is false, bs unchanged and a zero share.
        a = min(0.99, oe), oe = o e. The du, dv, dr2d terms lack their per-Gaussian factors
        2 inv and 2 inv / r2d, which `finish` applies once per record, not once per pair.
        depth: the layer renders depth (its values include z)."""
        i1a = 1.0 / (1.0 - a)
        tt = bs[B_T] * i1a  # T in front of this Gaussian, undoing its (1 - a)
        w = ti.select(ok, a * tt, 0.0)
        gc = bs[B_DC0] * gd[G_C0] + bs[B_DC1] * gd[G_C1] + bs[B_DC2] * gd[G_C2] + bs[B_DALPHA]
        share = ti.Vector([0.0] * GOUT, dt=real)
        if ti.static(depth):
            gc += bs[B_DDEPTH] * gd[G_Z]
            share[O_DZ] = bs[B_DDEPTH] * w
        d_a = tt * gc - bs[B_SUFFIX] * i1a  # the later Gaussians' share shrinks with (1 - a)
        bs[B_SUFFIX] += gc * w
        bs[B_T] = ti.select(ok, tt, bs[B_T])
        d_a = ti.select(ok & (oe < ALPHA_MAX), d_a, 0.0)  # a clamped alpha has no gradient
        if ti.static(appearance):
            share[O_DC0], share[O_DC1], share[O_DC2] = bs[B_DC0] * w, bs[B_DC1] * w, bs[B_DC2] * w
            share[O_DOPACITY] = d_a * e
        q = d_a * a  # dL/d(exponent); the exponent is -(dx^2 + dy^2) inv
        share[O_DU], share[O_DV], share[O_DR2D] = q * dx, q * dy, q * (dx * dx + dy * dy)
        return bs, share

    @ti.func
    def finish(acc, inv, r):
        """Apply d(exponent)/du = 2 inv dx, d/dv = 2 inv dy, d/dr2d = 2 inv d^2 / r2d."""
        acc[O_DU] *= 2.0 * inv
        acc[O_DV] *= 2.0 * inv
        acc[O_DR2D] *= 2.0 * inv / r
        return acc

    @ti.func
    def pixel_bstate(
        state: ti.template(), g_vals: ti.template(), g_alpha: ti.template(), g_depth: ti.template(), l, py, px, w, h
    ):
        """The backward state of pixel (px, py) of layer slot l in a w x h image: T final,
        suffix 0, its output grads, last. A pixel whose output grads are all zero gives every
        Gaussian a zero gradient, so its last is 0: no pair visits it (a loss on sampled pixels
        leaves most of them so)."""
        st = state[pixel_row(l, py, w, h) + px]
        gd = ti.cast(0.0, real)
        if ti.static(has_depth):
            if l == 0:
                gd = g_depth[py, px]
        gv = g_vals[l, py, px]
        ga = g_alpha[l, py, px]
        last = st[F_LAST]
        if gv[0] == 0.0 and gv[1] == 0.0 and gv[2] == 0.0 and ga == 0.0 and gd == 0.0:
            last = 0.0
        return ti.Vector([st[F_T], 0.0, gv[0], gv[1], gv[2], ga, gd, last], dt=real)

    @ti.func
    def band_grads(gd, kl, l: ti.template(), x0, x1, y0, y1, planes: ti.template()):
        """CPU path: Gaussian gd's (tile-local index kl) gradient record over the band's pixels
        in its box that it reaches before they stopped; updates their backward state in the
        band's planes (one per BSTATE slot, raster_common.py), a box row LANES columns at a time,
        the pixels outside the box or stopped before it masked. The record is summed per lane,
        then over the lanes."""
        u, v, o = gd[G_U], gd[G_V], gd[G_OPACITY]
        depth = ti.static(l == 0 and has_depth)
        sums = ti.Matrix([[0.0] * LANES for _ in range(GOUT)], dt=real)  # (GOUT, LANES)
        inv, recur, rx0, rx1, ry0, ry1, ex, qx, ey0, qy0, m = box(x0, x1, y0, y1, u, v, gd[G_CULL], gd[G_R2D])
        direct = ti.Vector([0.0] * LANES, dt=real)
        for w in range((rx1 - rx0 + LANES) // LANES):
            exl, dxl, ex, qx, cols, col0 = rf.window(w, rx0, rx1, x0, u, ex, qx, m)
            ey, qy = ey0, qy0
            for py in range(ry0, ry1 + 1):
                f = rf.lanes_of_row(exl, dxl, ey, py - v, recur, inv, direct)
                base = rf.plane_index(py - y0, col0)
                for j in range(LANES):  # a loop, not ti.static: LLVM's loop vectoriser takes it whole
                    i = base + j
                    e = ti.select(recur, exl[j], direct[j]) * f
                    a = ti.min(ALPHA_MAX, o * e)
                    ok = (a >= ALPHA_MIN) & (kl < planes[B_LAST][i]) & (j <= cols)  # &, not and: no branch
                    bs = ti.Vector([p[i] for p in planes], dt=real)
                    bs, share = pair_grad(bs, gd, e, o * e, a, dxl[j], py - v, ok, depth)
                    planes[B_T][i], planes[B_SUFFIX][i] = bs[B_T], bs[B_SUFFIX]
                    for c in ti.static(live_grads(l)):
                        sums[c, j] += share[c]
                ey, qy = ey * qy, qy * m
        acc = ti.Vector([0.0] * GOUT, dt=real)
        for c in ti.static(live_grads(l)):
            for j in ti.static(range(LANES)):
                acc[c] += sums[c, j]
        return finish(acc, inv, gd[G_R2D])

    @ti.func
    def store_grads(acc, g, gd, l: ti.template(), y0, y1, height, rect: ti.template(), g_out: ti.template()):
        """CPU path: Gaussian g's record acc from one band into g_out."""
        rc = rect[g]
        fy0, fy1 = row_span(0, height, gd[G_V], gd[G_CULL])  # all its rows in the image
        if (rc[R_X1] - rc[R_X0]) * (rc[R_Y1] - rc[R_Y0]) == 1 and y0 <= fy0 and fy1 < y1:
            g_out[l, g] = acc  # no other tile or band has it: a plain store
        else:  # one atomic add per Gaussian, band and gradient it can have
            for c in ti.static(live_grads(l)):
                g_out[l, g][c] += acc[c]

    @ti.func
    def pixel_thread(
        t,
        px,
        py,
        tile_start: ti.template(),
        pairs: ti.template(),
        gdata: ti.template(),
        width,
        height,
        state: ti.template(),
        g_vals: ti.template(),
        g_alpha: ti.template(),
        g_depth: ti.template(),
        g_out: ti.template(),
    ):
        """GPU path: pixel (px, py) of tile t in every layer, its tile's list back to front from
        its last contributor; an atomic add per pair."""
        start = tile_start[t]
        for l in ti.static(range(layers)):
            bs = pixel_bstate(state, g_vals, g_alpha, g_depth, l, py, px, width, height)
            stop = ti.min(tile_start[t + 1], start + ti.cast(bs[B_LAST], ti.i32))
            for kk in range(stop - start):
                g = pairs[stop - 1 - kk]  # back to front from the last contributor
                gd = gdata[l, stop - 1 - kk]
                if gd[G_CULL] > 0:
                    inv = 0.5 / (gd[G_R2D] * gd[G_R2D])
                    dx, dy = px - gd[G_U], py - gd[G_V]
                    e = ti.exp(-(dx * dx + dy * dy) * inv)
                    a = ti.min(ALPHA_MAX, gd[G_OPACITY] * e)
                    if a >= ALPHA_MIN:
                        depth = ti.static(l == 0 and has_depth)
                        bs, share = pair_grad(bs, gd, e, gd[G_OPACITY] * e, a, dx, dy, True, depth)
                        g_out[l, g] += finish(share, inv, gd[G_R2D])

    @ti.kernel
    def backward(
        tile_start: iarr1,  # (T+1,)
        pairs: iarr1,  # (P,) Gaussian ids sorted by (tile, depth)
        gdata: gvec,  # (L,P) records in pair order, as forward
        width: ti.i32,
        height: ti.i32,
        tiles_x: ti.i32,
        rows: ti.i32,  # rows per CPU task (raster_common.band_rows)
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread
        state: fvec,  # (L*H*W,) flat, from forward
        g_vals: v3arr3,  # (L,H,W,3) dL/d rendered values
        g_alpha: arr3,  # (L,H,W) dL/d alpha
        g_depth: arr2,  # (H,W) dL/d depth (ignored without the colour layer)
        rect: ivec4,  # (N,4) tile rectangles from project
        g_out: ovec,
    ):  # out (L,N) zeroed
        if ti.static(not cfg.gpu):
            n_tasks = rf.n_tasks(tile_start.shape[0] - 1, rows)
            for it in range(iterations):  # tasks interleaved over the threads (tasks.py)
                task = task_of(it, chunk, threads)
                if task < n_tasks:  # a layer and row band of a tile (raster_common.RasterFuncs)
                    lay, t, x0, x1, y0, y1 = rf.band_of(task, rows, tiles_x, width, height)
                    start, end = tile_start[t], tile_start[t + 1]
                    planes = [ti.Vector([0.0] * rf.n_plane, dt=real) for _ in ti.static(range(BSTATE))]
                    n_live = 0  # pairs in front of the deepest stop: later ones touch no pixel
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        bs = pixel_bstate(state, g_vals, g_alpha, g_depth, lay, py, px, width, height)
                        i = rf.plane_index(py - y0, px - x0)
                        for c in ti.static(range(BSTATE)):
                            planes[c][i] = bs[c]
                        n_live = ti.max(n_live, ti.min(ti.cast(bs[B_LAST], ti.i32), end - start))
                    for kk in range(n_live):
                        k = start + n_live - 1 - kk  # back to front
                        kl = ti.cast(k - start, real)
                        gd = gdata[lay, k]
                        for l in ti.static(range(layers)):  # static: depth is compiled per layer
                            if l == lay and touches_rows(gd, y0, y1):
                                g = pairs[k]
                                acc = band_grads(gd, kl, l, x0, x1, y0, y1, planes)
                                store_grads(acc, g, gd, l, y0, y1, height, rect, g_out)
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, px, py = rf.pixel_of(idx, tiles_x)
                if px < width and py < height:
                    pixel_thread(
                        t, px, py, tile_start, pairs, gdata, width, height, state, g_vals, g_alpha, g_depth, g_out
                    )

    return backward
