"""Stages 3-4: rasterize the sorted tile lists (forward) and back-propagate through them.

Two paths from one source, chosen by `ti.static(cfg.gpu)`:
- CPU (Taichi's outermost loop is the only parallel one): one task per layer and row band of a
  tile (`band_rows`, see config.MIN_CPU_TASKS) that walks the tile's Gaussians front to back and
  touches only the pixels inside each one's culling box, with the Gaussian evaluated by a
  separable recurrence (`_box`). A per-pixel loop over the whole list evaluates ~14x more
  exponentials than contribute for the one-pixel Gaussians of a SLAM map.
  Backward walks back to front, sums each Gaussian's gradients over the band's pixels locally and
  does one atomic add per Gaussian and band.
- GPU: one thread per pixel, one block per tile; each thread walks its tile's list (front to back
  with early exit; backward back to front from its last contributor) with atomics per pair.
  Compile-clean by construction; it also runs on the CPU backend, which is how the tests check it.

Per-pixel state is one vector per layer and pixel (config.FSTATE / BSTATE): a vector ndarray
element costs one address computation, where each scalar access costs its own (10x in the
inner loop, measured). The state arrays are flat, (L*H*W,) with index (l*H + py)*W + px, so that
the inner loop adds px to a per-row base (5-8% faster than 3-D indexing, measured). Layer slots:
see project.py. Both paths test alpha >= 1/255 exactly; the culling box only bounds where to look.
The per-Gaussian records arrive in pair order (autograd.py gathers them after binning), so each
task reads its tile's records one after another; the backward still takes the Gaussian ids
(`pairs`) to know where to add each gradient.
"""

import functools

import taichi as ti

from panotaichi.kernels.config import (
    B_DALPHA,
    B_DC0,
    B_DC1,
    B_DC2,
    B_DDEPTH,
    B_LAST,
    B_SUFFIX,
    B_T,
    F_LAST,
    F_T,
    G_C0,
    G_C1,
    G_C2,
    G_CULL,
    G_OPACITY,
    G_R2D,
    G_U,
    G_V,
    G_Z,
    O_DC0,
    O_DC1,
    O_DC2,
    O_DOPACITY,
    O_DR2D,
    O_DU,
    O_DV,
    O_DZ,
    R_X0,
    R_X1,
    R_Y0,
    R_Y1,
    ALPHA_MAX,
    ALPHA_MIN,
    BSTATE,
    FSTATE,
    GDATA,
    GOUT,
    MIN_CPU_TASKS,
    NOT_STOPPED,
    RECUR_MIN_R,
    T_MIN,
    KernelConfig,
)
from panotaichi.kernels.project import real_type
from panotaichi.kernels.tasks import spread, task_of


@ti.func
def _row_span(lo, hi, c, reach):
    """Integer range [a, b] of pixel indices within `reach` of `c`, clipped to [lo, hi)."""
    a = ti.cast(ti.ceil(ti.max(c - reach, lo - 1.0)), ti.i32)
    b = ti.cast(ti.floor(ti.min(c + reach, hi + 0.0)), ti.i32)
    return ti.max(a, lo), ti.min(b, hi - 1)


@ti.func
def _box(x0, x1, y0, y1, u, v, reach, r):
    """The pixels of tile [x0,x1)x[y0,y1) within `reach` of (u, v), and the Gaussian on them.

    exp(-((px-u)^2 + (py-v)^2) inv) = ex(px) * ey(py), and along a row ex(px+1) = ex(px) * qx,
    qx(px+1) = qx(px) * m with qx = exp(-(2(px-u)+1) inv), m = exp(-2 inv) (the same in y): five
    exponentials per Gaussian and tile instead of one per pixel, the rest multiplications. The
    factors are exact up to rounding (<= 16 steps per tile); qx grows like exp(reach/r^2), which
    would overflow for sub-pixel r, so below RECUR_MIN_R the kernels take the direct exponential
    (such Gaussians cover a pixel or two anyway).
    Returns inv = 1/(2 r^2), recur, rx0, rx1, ry0, ry1 (inclusive), ex0, qx0, ey0, qy0, m.
    """
    inv = 0.5 / (r * r)
    rx0, rx1 = _row_span(x0, x1, u, reach)
    ry0, ry1 = _row_span(y0, y1, v, reach)
    recur = r >= RECUR_MIN_R
    ex0, qx0, ey0, qy0, m = inv * 0.0, inv * 0.0, inv * 0.0, inv * 0.0, inv * 0.0
    if recur:
        dx, dy = rx0 - u, ry0 - v
        ex0, qx0 = ti.exp(-dx * dx * inv), ti.exp(-(2.0 * dx + 1.0) * inv)
        ey0, qy0 = ti.exp(-dy * dy * inv), ti.exp(-(2.0 * dy + 1.0) * inv)
        m = ti.exp(-2.0 * inv)
    return inv, recur, rx0, rx1, ry0, ry1, ex0, qx0, ey0, qy0, m


@ti.func
def _step(recur, ex, qx, ey, m, dx, dy, inv):
    """The Gaussian at the next pixel of a row of `_box`: (e, ex, qx) after stepping one column."""
    e = ex * ey
    if not recur:
        e = ti.exp(-(dx * dx + dy * dy) * inv)
    return e, ex * qx, qx * m


def band_rows(cfg: KernelConfig, n_tiles: int) -> int:
    """Rows per CPU task: the fewest bands per tile that give MIN_CPU_TASKS tasks (config.py)."""
    n_layers = int(cfg.color) + int(cfg.semantic)
    bands = min(cfg.tile, -(-MIN_CPU_TASKS // max(1, n_layers * n_tiles)))
    return -(-cfg.tile // bands)


def cpu_schedule(cfg: KernelConfig, n_tiles: int, threads: int) -> tuple[int, int, int, int]:
    """(rows, iterations, chunk, threads): the kernels' row bands and their interleaved loop."""
    rows = band_rows(cfg, n_tiles)
    n_tasks = (int(cfg.color) + int(cfg.semantic)) * n_tiles * -(-cfg.tile // rows)
    return (rows, *spread(n_tasks, threads), threads)


@functools.lru_cache(maxsize=None)
def raster_kernels(cfg: KernelConfig):
    """(forward, backward) rasterization kernels compiled for `cfg`."""
    real = real_type(cfg)
    gvec = ti.types.ndarray(dtype=ti.types.vector(GDATA, real), ndim=2)
    ovec = ti.types.ndarray(dtype=ti.types.vector(GOUT, real), ndim=2)
    fvec = ti.types.ndarray(dtype=ti.types.vector(FSTATE, real), ndim=1)
    bvec = ti.types.ndarray(dtype=ti.types.vector(BSTATE, real), ndim=1)
    arr2 = ti.types.ndarray(dtype=real, ndim=2)
    arr3 = ti.types.ndarray(dtype=real, ndim=3)
    v3arr3 = ti.types.ndarray(dtype=ti.types.vector(3, real), ndim=3)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    ivec4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)
    n_layers = int(cfg.color) + int(cfg.semantic)
    has_depth = cfg.color  # slot 0 is the colour layer exactly when it is rendered
    tile, gpu, appearance = cfg.tile, cfg.gpu, cfg.grad_appearance
    block = tile * tile

    @ti.func
    def band_of(task, rows, tiles_x, width, height):
        """CPU path: task -> (layer, tile, x0, x1, y0, y1), its pixel rectangle (may be empty)
        for bands of `rows` rows. The layer varies fastest, so that neighbouring tasks read the
        same pair list."""
        bands = (tile + rows - 1) // rows
        lay, tb = task % n_layers, task // n_layers
        t, b = tb // bands, tb % bands
        x0, ty0 = (t % tiles_x) * tile, (t // tiles_x) * tile
        y0 = ty0 + b * rows
        x1 = ti.min(x0 + tile, width)
        y1 = ti.max(y0, ti.min(y0 + rows, ty0 + tile, height))
        return lay, t, x0, x1, y0, y1

    @ti.func
    def touches_rows(gd, y0, y1):
        """A Gaussian's culling box may reach rows [y0, y1) (a superset of `_row_span`'s)."""
        return gd[G_CULL] > 0 and gd[G_V] - gd[G_CULL] < y1 and gd[G_V] + gd[G_CULL] > y0 - 1

    @ti.func
    def pixel_of(idx, tiles_x):
        """GPU path: thread idx -> (tile, px, py); each block of tile*tile threads is one tile."""
        t, j = idx // block, idx % block
        return t, (t % tiles_x) * tile + j % tile, (t // tiles_x) * tile + j // tile

    @ti.func
    def fresh_state():
        """A pixel before any Gaussian: T = 1, sums 0, not stopped."""
        return ti.Vector([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, NOT_STOPPED], dt=real)

    @ti.func
    def contrib(gd):
        """What a Gaussian adds to a pixel's forward state per unit weight a*T: its values,
        1 to alpha, z to depth (T and last are updated separately)."""
        return ti.Vector([0.0, gd[G_C0], gd[G_C1], gd[G_C2], 1.0, gd[G_Z], 0.0], dt=real)

    @ti.kernel
    def forward(
        tile_start: iarr1,  # (T+1,) pair range of each tile
        gdata: gvec,  # (L,P) records from project in pair order: by (tile, depth)
        width: ti.i32,
        height: ti.i32,
        tiles_x: ti.i32,
        rows: ti.i32,  # rows per CPU task (band_rows)
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread
        state: fvec,
    ):  # out (L*H*W,) flat
        if ti.static(not gpu):
            n_tasks = (tile_start.shape[0] - 1) * n_layers * ((tile + rows - 1) // rows)
            for it in range(iterations):  # tasks interleaved over the threads (tasks.py)
                task = task_of(it, chunk, threads)
                if task < n_tasks:
                    lay, t, x0, x1, y0, y1 = band_of(task, rows, tiles_x, width, height)
                    start, end = tile_start[t], tile_start[t + 1]
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        state[(lay * height + py) * width + px] = fresh_state()
                    # The band is finished once all its pixels have stopped (opaque maps).
                    n_open = (x1 - x0) * (y1 - y0)
                    k = start
                    while k < end and n_open > 0:
                        kl = ti.cast(k - start, real)
                        gd = gdata[lay, k]
                        if touches_rows(gd, y0, y1):
                            u, v, o = gd[G_U], gd[G_V], gd[G_OPACITY]
                            add = contrib(gd)
                            inv, recur, rx0, rx1, ry0, ry1, ex0, qx0, ey, qy, m = _box(
                                x0, x1, y0, y1, u, v, gd[G_CULL], gd[G_R2D]
                            )
                            for py in range(ry0, ry1 + 1):
                                ex, qx = ex0, qx0
                                row = (lay * height + py) * width
                                for px in range(rx0, rx1 + 1):
                                    e, ex, qx = _step(recur, ex, qx, ey, m, px - u, py - v, inv)
                                    a = ti.min(ALPHA_MAX, o * e)
                                    if a >= ALPHA_MIN:
                                        st = state[row + px]
                                        if kl < st[F_LAST]:
                                            tn = st[F_T] * (1.0 - a)
                                            if tn < T_MIN:
                                                st[F_LAST] = kl
                                                n_open -= 1
                                            else:
                                                st += (a * st[F_T]) * add
                                                st[F_T] = tn
                                            state[row + px] = st
                                ey, qy = ey * qy, qy * m
                        k += 1
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, px, py = pixel_of(idx, tiles_x)
                if px < width and py < height:
                    start = tile_start[t]
                    for l in ti.static(range(n_layers)):
                        st = fresh_state()
                        for k in range(start, tile_start[t + 1]):
                            gd = gdata[l, k]
                            if gd[G_CULL] > 0:
                                inv = 0.5 / (gd[G_R2D] * gd[G_R2D])
                                a = ti.min(
                                    ALPHA_MAX,
                                    gd[G_OPACITY] * ti.exp(-((px - gd[G_U]) ** 2 + (py - gd[G_V]) ** 2) * inv),
                                )
                                if a >= ALPHA_MIN:
                                    tn = st[F_T] * (1.0 - a)
                                    if tn < T_MIN:
                                        st[F_LAST] = ti.cast(k - start, real)
                                        break
                                    st += (a * st[F_T]) * contrib(gd)
                                    st[F_T] = tn
                        state[(l * height + py) * width + px] = st

    def live_grads(l):
        """The g_out components layer slot l can make nonzero: du, dv, dr2d always; dz where the
        layer renders depth; do and the values with appearance gradients. A float atomic add is
        a compare-and-swap loop on the CPU, so the others (zero) are not added."""
        comps = [O_DU, O_DV, O_DR2D] + ([O_DZ] if l == 0 and has_depth else [])
        return comps + ([O_DOPACITY, O_DC0, O_DC1, O_DC2] if appearance else [])

    @ti.func
    def pair_grad(bs, gd, e, oe, a, dx, dy, acc, depth: ti.template()):
        """One pair's backward: updates the pixel state bs (T, suffix) and the Gaussian's
        gradient record acc (du, dv, dz, dr2d, do, dc0..2). a = min(0.99, oe), oe = o e.
        acc[O_DU], acc[O_DV], acc[O_DR2D] collect the geometric terms without their per-Gaussian factors
        2 inv and 2 inv / r2d, which `finish` applies once per record, not once per pair.
        depth: the layer renders depth (its values include z)."""
        i1a = 1.0 / (1.0 - a)
        tt = bs[B_T] * i1a  # T in front of this Gaussian, undoing its (1 - a)
        w = a * tt
        gc = bs[B_DC0] * gd[G_C0] + bs[B_DC1] * gd[G_C1] + bs[B_DC2] * gd[G_C2] + bs[B_DALPHA]
        if ti.static(depth):
            gc += bs[B_DDEPTH] * gd[G_Z]
            acc[O_DZ] += bs[B_DDEPTH] * w
        d_a = tt * gc - bs[B_SUFFIX] * i1a  # the later Gaussians' share shrinks with (1 - a)
        bs[B_SUFFIX] += gc * w
        bs[B_T] = tt
        if ti.static(appearance):
            acc[O_DC0] += bs[B_DC0] * w
            acc[O_DC1] += bs[B_DC1] * w
            acc[O_DC2] += bs[B_DC2] * w
        if oe < ALPHA_MAX:  # a clamped alpha has no gradient
            if ti.static(appearance):
                acc[O_DOPACITY] += d_a * e
            q = d_a * a  # dL/d(exponent); the exponent is -(dx^2 + dy^2) inv
            acc[O_DU] += q * dx
            acc[O_DV] += q * dy
            acc[O_DR2D] += q * (dx * dx + dy * dy)
        return bs, acc

    @ti.func
    def finish(acc, inv, r):
        """Apply d(exponent)/du = 2 inv dx, d/dv = 2 inv dy, d/dr2d = 2 inv d^2 / r2d."""
        acc[O_DU] *= 2.0 * inv
        acc[O_DV] *= 2.0 * inv
        acc[O_DR2D] *= 2.0 * inv / r
        return acc

    @ti.func
    def pixel_bstate(
        state: ti.template(),
        g_vals: ti.template(),
        g_alpha: ti.template(),
        g_depth: ti.template(),
        l,
        py,
        px,
        height,
        width,
    ):
        """The backward state of a pixel: T final, suffix 0, its output grads, last. A pixel
        whose output grads are all zero gives every Gaussian a zero gradient, so its last is 0:
        no pair visits it (a loss on sampled pixels leaves most of them so)."""
        st = state[(l * height + py) * width + px]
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

    @ti.kernel
    def backward(
        tile_start: iarr1,  # (T+1,)
        pairs: iarr1,  # (P,) Gaussian ids sorted by (tile, depth)
        gdata: gvec,  # (L,P) records in pair order, as forward
        width: ti.i32,
        height: ti.i32,
        tiles_x: ti.i32,
        rows: ti.i32,  # rows per CPU task (band_rows)
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread
        state: fvec,  # (L*H*W,) flat, from forward
        g_vals: v3arr3,  # (L,H,W,3) dL/d rendered values
        g_alpha: arr3,  # (L,H,W) dL/d alpha
        g_depth: arr2,  # (H,W) dL/d depth (ignored without the colour layer)
        rect: ivec4,  # (N,4) tile rectangles from project
        bstate: bvec,  # scratch (L*H*W,) flat (CPU path)
        g_out: ovec,
    ):  # out (L,N) zeroed
        if ti.static(not gpu):
            n_tasks = (tile_start.shape[0] - 1) * n_layers * ((tile + rows - 1) // rows)
            for it in range(iterations):  # tasks interleaved over the threads (tasks.py)
                task = task_of(it, chunk, threads)
                if task < n_tasks:
                    lay, t, x0, x1, y0, y1 = band_of(task, rows, tiles_x, width, height)
                    start, end = tile_start[t], tile_start[t + 1]
                    n_live = 0  # pairs in front of the deepest stop: later ones touch no pixel
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        bs = pixel_bstate(state, g_vals, g_alpha, g_depth, lay, py, px, height, width)
                        bstate[(lay * height + py) * width + px] = bs
                        n_live = ti.max(n_live, ti.min(ti.cast(bs[B_LAST], ti.i32), end - start))
                    for kk in range(n_live):
                        k = start + n_live - 1 - kk  # back to front
                        kl = ti.cast(k - start, real)
                        gd = gdata[lay, k]
                        for l in ti.static(range(n_layers)):  # static: depth is compiled per layer
                            if l == lay and touches_rows(gd, y0, y1):
                                g = pairs[k]
                                u, v, o = gd[G_U], gd[G_V], gd[G_OPACITY]
                                acc = ti.Vector([0.0] * GOUT, dt=real)
                                inv, recur, rx0, rx1, ry0, ry1, ex0, qx0, ey, qy, m = _box(
                                    x0, x1, y0, y1, u, v, gd[G_CULL], gd[G_R2D]
                                )
                                for py in range(ry0, ry1 + 1):
                                    ex, qx = ex0, qx0
                                    row = (l * height + py) * width
                                    for px in range(rx0, rx1 + 1):
                                        e, ex, qx = _step(recur, ex, qx, ey, m, px - u, py - v, inv)
                                        a = ti.min(ALPHA_MAX, o * e)
                                        if a >= ALPHA_MIN:
                                            bs = bstate[row + px]
                                            if kl < bs[B_LAST]:
                                                bs, acc = pair_grad(
                                                    bs,
                                                    gd,
                                                    e,
                                                    o * e,
                                                    a,
                                                    px - u,
                                                    py - v,
                                                    acc,
                                                    ti.static(l == 0 and has_depth),
                                                )
                                                bstate[row + px] = bs
                                    ey, qy = ey * qy, qy * m
                                acc = finish(acc, inv, gd[G_R2D])
                                rc = rect[g]
                                fy0, fy1 = _row_span(0, height, v, gd[G_CULL])  # all its rows in the image
                                if (rc[R_X1] - rc[R_X0]) * (rc[R_Y1] - rc[R_Y0]) == 1 and y0 <= fy0 and fy1 < y1:
                                    g_out[l, g] = acc  # no other tile or band has it: a plain store
                                else:  # one atomic add per Gaussian, band and gradient it can have
                                    for c in ti.static(live_grads(l)):
                                        g_out[l, g][c] += acc[c]
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, px, py = pixel_of(idx, tiles_x)
                if px < width and py < height:
                    start = tile_start[t]
                    for l in ti.static(range(n_layers)):
                        bs = pixel_bstate(state, g_vals, g_alpha, g_depth, l, py, px, height, width)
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
                                    acc = ti.Vector([0.0] * GOUT, dt=real)
                                    bs, acc = pair_grad(
                                        bs, gd, e, gd[G_OPACITY] * e, a, dx, dy, acc, ti.static(l == 0 and has_depth)
                                    )
                                    g_out[l, g] += finish(acc, inv, gd[G_R2D])

    return forward, backward
