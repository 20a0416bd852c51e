"""Stage 3, what the forward and backward rasterizers share: the task layout and the box.

Two paths, chosen by `ti.static(cfg.gpu)` in each kernel:
- CPU (Taichi's outermost loop is the only parallel one): one task per layer and row band of a
  tile (`band_rows`, see config.MIN_CPU_TASKS) that walks the tile's Gaussians and touches only
  the pixels inside each one's culling box, with the Gaussian evaluated by a separable
  recurrence (`box`). A per-pixel loop over the whole list evaluates ~14x more exponentials than
  contribute for the one-pixel Gaussians of a SLAM map.
- GPU: one thread per pixel, one block per tile (`RasterFuncs.pixel_of`); each thread walks its
  tile's list. Compile-clean by construction; it also runs on the CPU backend, which is how the
  tests check it.

Per-pixel state is one vector per layer and pixel (config.FSTATE / BSTATE): a vector ndarray
element costs one address computation, where each scalar access costs its own (10x in the inner
loop, measured). The state arrays are flat, (L*H*W,) with index `pixel_row(l, py) + px`, so that
the inner loop adds px to a per-row base (5-8% faster than 3-D indexing, measured). Layer slots:
see project.py. Both paths test alpha >= 1/255 exactly; the culling box only bounds where to look.
The per-Gaussian records (config.GDATA) arrive in pair order (jobs.py gathers them after
binning), so each task reads its tile's records one after another.
"""

import functools
from typing import NamedTuple

import taichi as ti

from panotaichi.kernels.config import G_CULL, G_V, MIN_CPU_TASKS, RECUR_MIN_R, KernelConfig
from panotaichi.kernels.tasks import spread


@ti.func
def row_span(lo, hi, c, reach):
    """Integer range [a, b] of pixel indices within `reach` of `c`, clipped to [lo, hi)."""
    a = ti.cast(ti.ceil(ti.max(c - reach, lo - 1.0)), ti.i32)
    b = ti.cast(ti.floor(ti.min(c + reach, hi + 0.0)), ti.i32)
    return ti.max(a, lo), ti.min(b, hi - 1)


@ti.func
def box(x0, x1, y0, y1, u, v, reach, r):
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
    rx0, rx1 = row_span(x0, x1, u, reach)
    ry0, ry1 = row_span(y0, y1, v, reach)
    recur = r >= RECUR_MIN_R
    ex0, qx0, ey0, qy0, m = inv * 0.0, inv * 0.0, inv * 0.0, inv * 0.0, inv * 0.0
    if recur:
        dx, dy = rx0 - u, ry0 - v
        ex0, qx0 = ti.exp(-dx * dx * inv), ti.exp(-(2.0 * dx + 1.0) * inv)
        ey0, qy0 = ti.exp(-dy * dy * inv), ti.exp(-(2.0 * dy + 1.0) * inv)
        m = ti.exp(-2.0 * inv)
    return inv, recur, rx0, rx1, ry0, ry1, ex0, qx0, ey0, qy0, m


@ti.func
def step(recur, ex, qx, ey, m, dx, dy, inv):
    """The Gaussian at the next pixel of a row of `box`: (e, ex, qx) after stepping one column."""
    e = ex * ey
    if not recur:
        e = ti.exp(-(dx * dx + dy * dy) * inv)
    return e, ex * qx, qx * m


@ti.func
def touches_rows(gd, y0, y1):
    """A Gaussian's culling box (record gd) may reach rows [y0, y1) (a superset of `row_span`'s)."""
    return gd[G_CULL] > 0 and gd[G_V] - gd[G_CULL] < y1 and gd[G_V] + gd[G_CULL] > y0 - 1


@ti.func
def pixel_row(l, py, width, height):
    """Index of pixel (0, py) of layer slot l in a flat (L*H*W,) state array."""
    return (l * height + py) * width


def n_layers(cfg: KernelConfig) -> int:
    """Layer slots L of a call: 1 or 2."""
    return int(cfg.color) + int(cfg.semantic)


def band_rows(cfg: KernelConfig, n_tiles: int) -> int:
    """Rows per CPU task: the fewest bands per tile that give MIN_CPU_TASKS tasks (config.py)."""
    bands = min(cfg.tile, -(-MIN_CPU_TASKS // max(1, n_layers(cfg) * n_tiles)))
    return -(-cfg.tile // bands)


def cpu_schedule(cfg: KernelConfig, n_tiles: int, threads: int) -> tuple[int, int, int, int]:
    """(rows, iterations, chunk, threads): the kernels' row bands and their interleaved loop."""
    rows = band_rows(cfg, n_tiles)
    n_tasks = n_layers(cfg) * n_tiles * -(-cfg.tile // rows)
    return (rows, *spread(n_tasks, threads), threads)


class RasterFuncs(NamedTuple):
    """The task layout of both kernels for one config (its tile side and layer count)."""

    n_tasks: object  # (n_tiles, rows) -> CPU tasks
    band_of: object  # CPU: task -> (layer, tile, x0, x1, y0, y1)
    pixel_of: object  # GPU: thread -> (tile, px, py)


@functools.lru_cache(maxsize=None)
def raster_funcs(cfg: KernelConfig) -> RasterFuncs:
    """The ti.funcs of the task layout, specialised on cfg's tile side and layer count."""
    tile, layers = cfg.tile, n_layers(cfg)
    block = tile * tile

    @ti.func
    def n_tasks(n_tiles, rows):
        return n_tiles * layers * ((tile + rows - 1) // rows)

    @ti.func
    def band_of(task, rows, tiles_x, width, height):
        """CPU path: task -> (layer, tile, x0, x1, y0, y1), its pixel rectangle (may be empty)
        for bands of `rows` rows. The layer varies fastest, so that neighbouring tasks read the
        same pair list."""
        bands = (tile + rows - 1) // rows
        lay, tb = task % layers, task // layers
        t, b = tb // bands, tb % bands
        x0, ty0 = (t % tiles_x) * tile, (t // tiles_x) * tile
        y0 = ty0 + b * rows
        x1 = ti.min(x0 + tile, width)
        y1 = ti.max(y0, ti.min(y0 + rows, ty0 + tile, height))
        return lay, t, x0, x1, y0, y1

    @ti.func
    def pixel_of(idx, tiles_x):
        """GPU path: thread idx -> (tile, px, py); each block of tile*tile threads is one tile."""
        t, j = idx // block, idx % block
        return t, (t % tiles_x) * tile + j % tile, (t // tiles_x) * tile + j // tile

    return RasterFuncs(n_tasks, band_of, pixel_of)
