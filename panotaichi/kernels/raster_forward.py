"""Stage 3 forward: composite each tile's sorted Gaussians front to back into per-pixel state.

CPU path: a task walks its band's Gaussians front to back and splats each one on the pixels of
its box (`splat_band`), until every pixel of the band has stopped. GPU path: a thread walks its
pixel's tile list front to back with early exit. Layout and shared helpers: raster_common.py.
The state each pixel ends with (config.FSTATE: T, values, alpha, depth, last) is what the
backward (raster_backward.py) starts from.
"""

import functools

import taichi as ti

from panotaichi.kernels.config import ALPHA_MAX, ALPHA_MIN, F_ALPHA, F_C0, F_C1, F_C2, F_DEPTH, F_LAST, F_T, FSTATE
from panotaichi.kernels.config import GDATA, LANES, NOT_STOPPED, T_MIN
from panotaichi.kernels.config import G_C0, G_C1, G_C2, G_CULL, G_OPACITY, G_R2D, G_U, G_V, G_Z, KernelConfig
from panotaichi.kernels.project import real_type
from panotaichi.kernels.raster_common import box, n_layers, pixel_row, raster_funcs, touches_rows
from panotaichi.kernels.tasks import task_of


@functools.lru_cache(maxsize=None)
def forward_kernel(cfg: KernelConfig):
    """The forward rasterization kernel compiled for `cfg`."""
    real = real_type(cfg)
    gvec = ti.types.ndarray(dtype=ti.types.vector(GDATA, real), ndim=2)
    fvec = ti.types.ndarray(dtype=ti.types.vector(FSTATE, real), ndim=1)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    layers, rf, block = n_layers(cfg), raster_funcs(cfg), cfg.tile * cfg.tile

    fresh = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, NOT_STOPPED)  # a pixel before any Gaussian: T = 1, sums 0, open

    @ti.func
    def fresh_state():
        """A pixel before any Gaussian (`fresh`)."""
        return ti.Vector(fresh, dt=real)

    @ti.func
    def contrib(gd):
        """What a Gaussian adds to a pixel's forward state per unit weight a*T: its values,
        1 to alpha, z to depth (T and last are updated separately)."""
        return ti.Vector([0.0, gd[G_C0], gd[G_C1], gd[G_C2], 1.0, gd[G_Z], 0.0], dt=real)

    @ti.func
    def splat_band(gd, kl, x0, x1, y0, y1, n_open, row_open: ti.template(), planes: ti.template()):
        """CPU path: Gaussian gd (tile-local index kl) over the band's pixels in its box, each
        pixel that has not stopped before it; a row whose pixels have all stopped is skipped.
        The state is the band's planes (one per FSTATE slot, raster_common.py), a box row LANES
        columns at a time, the pixels outside the box or stopped before it masked. Returns
        n_open, the band's pixels still open, less those that stop at it; row_open (tile,) holds
        the same count per row of the band."""
        u, v, o, z = gd[G_U], gd[G_V], gd[G_OPACITY], gd[G_Z]
        c0, c1, c2 = gd[G_C0], gd[G_C1], gd[G_C2]
        inv, recur, rx0, rx1, ry0, ry1, ex, qx, ey0, qy0, m = box(x0, x1, y0, y1, u, v, gd[G_CULL], gd[G_R2D])
        direct = ti.Vector([0.0] * LANES, dt=real)
        for w in range((rx1 - rx0 + LANES) // LANES):
            exl, dxl, ex, qx, cols, col0 = rf.window(w, rx0, rx1, x0, u, ex, qx, m)
            ey, qy = ey0, qy0
            for py in range(ry0, ry1 + 1):
                if row_open[py - y0] > 0:
                    f = rf.lanes_of_row(exl, dxl, ey, py - v, recur, inv, direct)
                    base = rf.plane_index(py - y0, col0)
                    stops = 0
                    for j in range(LANES):  # a loop, not ti.static: LLVM's loop vectoriser takes it whole
                        i = base + j
                        a = ti.min(ALPHA_MAX, o * ti.select(recur, exl[j], direct[j]) * f)
                        t = planes[F_T][i]
                        ok = (a >= ALPHA_MIN) & (kl < planes[F_LAST][i]) & (j <= cols)  # &, not and: no branch
                        tn = t * (1.0 - a)
                        stop = ok & (tn < T_MIN)
                        go = ok & ~stop
                        wt = ti.select(go, a * t, 0.0)
                        planes[F_LAST][i] = ti.select(stop, kl, planes[F_LAST][i])
                        planes[F_T][i] = ti.select(go, tn, t)
                        planes[F_C0][i] += wt * c0
                        planes[F_C1][i] += wt * c1
                        planes[F_C2][i] += wt * c2
                        planes[F_ALPHA][i] += wt
                        planes[F_DEPTH][i] += wt * z
                        stops += ti.select(stop, 1, 0)
                    n_open -= stops
                    row_open[py - y0] -= stops
                ey, qy = ey * qy, qy * m
        return n_open

    @ti.func
    def pixel_thread(t, px, py, tile_start: ti.template(), gdata: ti.template(), width, height, state: ti.template()):
        """GPU path: pixel (px, py) of tile t in every layer, its tile's list front to back."""
        start = tile_start[t]
        for l in ti.static(range(layers)):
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
            state[pixel_row(l, py, width, height) + px] = st

    @ti.kernel
    def forward(
        tile_start: iarr1,  # (T+1,) pair range of each tile
        gdata: gvec,  # (L,P) records from project in pair order: by (tile, depth)
        width: ti.i32,
        height: ti.i32,
        tiles_x: ti.i32,
        rows: ti.i32,  # rows per CPU task (raster_common.band_rows)
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread
        state: fvec,
    ):  # out (L*H*W,) flat
        if ti.static(not cfg.gpu):
            n_tasks = rf.n_tasks(tile_start.shape[0] - 1, rows)
            for it in range(iterations):  # tasks interleaved over the threads (tasks.py)
                task = task_of(it, chunk, threads)
                if task < n_tasks:  # a layer and row band of a tile (raster_common.RasterFuncs)
                    lay, t, x0, x1, y0, y1 = rf.band_of(task, rows, tiles_x, width, height)
                    start, end = tile_start[t], tile_start[t + 1]
                    planes = [ti.Vector([v] * rf.n_plane, dt=real) for v in ti.static(fresh)]
                    # The band is finished once all its pixels have stopped (opaque maps).
                    n_open = (x1 - x0) * (y1 - y0)
                    row_open = ti.Vector([0] * cfg.tile, dt=ti.i32)
                    for r in range(y1 - y0):
                        row_open[r] = x1 - x0
                    k = start
                    while k < end and n_open > 0:
                        kl = ti.cast(k - start, real)
                        gd = gdata[lay, k]
                        if touches_rows(gd, y0, y1):
                            n_open = splat_band(gd, kl, x0, x1, y0, y1, n_open, row_open, planes)
                        k += 1
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        i = rf.plane_index(py - y0, px - x0)
                        state[pixel_row(lay, py, width, height) + px] = ti.Vector([p[i] for p in planes], dt=real)
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, px, py = rf.pixel_of(idx, tiles_x)
                if px < width and py < height:
                    pixel_thread(t, px, py, tile_start, gdata, width, height, state)

    return forward
