"""Stage 3 forward: composite each tile's sorted Gaussians front to back into per-pixel state.

CPU path: a task walks its band's Gaussians front to back and splats each one on the pixels of
its box (`splat_band`), until every pixel of the band has stopped. GPU path: a thread walks its
pixel's tile list front to back with early exit. Layout and shared helpers: raster_common.py.
The state each pixel ends with (config.FSTATE: T, values, alpha, depth, last) is what the
backward (raster_backward.py) starts from.
"""

import functools

import taichi as ti

from panotaichi.kernels.config import ALPHA_MAX, ALPHA_MIN, F_LAST, F_T, FSTATE, GDATA, NOT_STOPPED, T_MIN
from panotaichi.kernels.config import G_C0, G_C1, G_C2, G_CULL, G_OPACITY, G_R2D, G_U, G_V, G_Z, KernelConfig
from panotaichi.kernels.project import real_type
from panotaichi.kernels.raster_common import box, n_layers, pixel_row, raster_funcs, step, touches_rows
from panotaichi.kernels.tasks import task_of


@functools.lru_cache(maxsize=None)
def forward_kernel(cfg: KernelConfig):
    """The forward rasterization kernel compiled for `cfg`."""
    real = real_type(cfg)
    gvec = ti.types.ndarray(dtype=ti.types.vector(GDATA, real), ndim=2)
    fvec = ti.types.ndarray(dtype=ti.types.vector(FSTATE, real), ndim=1)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    layers, rf, block = n_layers(cfg), raster_funcs(cfg), cfg.tile * cfg.tile

    @ti.func
    def fresh_state():
        """A pixel before any Gaussian: T = 1, sums 0, not stopped."""
        return ti.Vector([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, NOT_STOPPED], dt=real)

    @ti.func
    def contrib(gd):
        """What a Gaussian adds to a pixel's forward state per unit weight a*T: its values,
        1 to alpha, z to depth (T and last are updated separately)."""
        return ti.Vector([0.0, gd[G_C0], gd[G_C1], gd[G_C2], 1.0, gd[G_Z], 0.0], dt=real)

    @ti.func
    def splat_band(gd, kl, lay, x0, x1, y0, y1, width, height, n_open, row_open: ti.template(), state: ti.template()):
        """CPU path: Gaussian gd (tile-local index kl) over the band's pixels in its box, each
        pixel that has not stopped before it; a row whose pixels have all stopped is skipped.
        Returns n_open, the band's pixels still open, less those that stop at it; row_open
        (tile,) holds the same count per row of the band."""
        u, v, o = gd[G_U], gd[G_V], gd[G_OPACITY]
        add = contrib(gd)
        inv, recur, rx0, rx1, ry0, ry1, ex0, qx0, ey, qy, m = box(x0, x1, y0, y1, u, v, gd[G_CULL], gd[G_R2D])
        for py in range(ry0, ry1 + 1):
            if row_open[py - y0] > 0:
                ex, qx = ex0, qx0
                row = pixel_row(lay, py, width, height)
                for px in range(rx0, rx1 + 1):
                    e, ex, qx = step(recur, ex, qx, ey, m, px - u, py - v, inv)
                    a = ti.min(ALPHA_MAX, o * e)
                    if a >= ALPHA_MIN:
                        st = state[row + px]
                        if kl < st[F_LAST]:
                            tn = st[F_T] * (1.0 - a)
                            if tn < T_MIN:
                                st[F_LAST] = kl
                                n_open -= 1
                                row_open[py - y0] -= 1
                            else:
                                st += (a * st[F_T]) * add
                                st[F_T] = tn
                            state[row + px] = st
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
                    for py, px in ti.ndrange((y0, y1), (x0, x1)):
                        state[pixel_row(lay, py, width, height) + px] = fresh_state()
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
                            n_open = splat_band(gd, kl, lay, x0, x1, y0, y1, width, height, n_open, row_open, state)
                        k += 1
        else:
            ti.loop_config(block_dim=block)
            for idx in range((tile_start.shape[0] - 1) * block):
                t, px, py = rf.pixel_of(idx, tiles_x)
                if px < width and py < height:
                    pixel_thread(t, px, py, tile_start, gdata, width, height, state)

    return forward
