"""Stage 3, what the forward and backward rasterizers share: the task layout and the box.

Two paths, chosen by `ti.static(cfg.gpu)` in each kernel:
- CPU (Taichi's outermost loop is the only parallel one): one task per layer and row band of a
  tile (`band_rows`, see config.MIN_CPU_TASKS) that walks the tile's Gaussians and touches only
  the pixels inside each one's culling box, with the Gaussian evaluated by a separable
  recurrence (`box`). A per-pixel loop over the whole list evaluates ~14x more exponentials than
  contribute for the one-pixel Gaussians of a SLAM map. A task keeps its band's pixel state in
  local planes (one per state slot, rows `stride` = tile + LANES apart, so that a window of
  LANES columns from any column of the tile stays inside its row) and does a box row LANES
  columns at a time (`window`, `lanes_of_row`): the lanes outside the box or past their pixel's
  stop are masked by selects, no branch, so LLVM's loop vectoriser makes one AVX2 operation of
  each step. An ndarray cannot take that place: Taichi reloads its data pointer after every
  store, which keeps a loop over it scalar.
- GPU: one thread per pixel, one block per tile (`RasterFuncs.pixel_of`); each thread walks its
  tile's list. Compile-clean by construction; it also runs on the CPU backend, which is how the
  tests check it.

The forward's result is one vector per layer and pixel (config.FSTATE), in a flat (L*H*W,)
array with index `pixel_row(l, py) + px`; a pixel's backward state (config.BSTATE) is a vector
in the GPU path and the band's planes in the CPU path. Layer slots: see project.py. Both paths
test alpha >= 1/255 exactly; the culling box only bounds where to look.
The per-Gaussian records (config.GDATA) arrive in pair order (jobs.py gathers them after
binning), so each task reads its tile's records one after another.
"""

import functools
from typing import NamedTuple

import taichi as ti

from panotaichi.kernels.config import G_CULL, G_V, LANES, MIN_CPU_TASKS, RECUR_MIN_R, KernelConfig
from panotaichi.kernels.project import real_type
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
    window: object  # CPU: a box row's window of LANES columns
    lanes_of_row: object  # CPU: the Gaussian on a window's lanes in one row, as a factor
    plane_index: object  # CPU: (py, px) - (y0, x0) -> index in a band's planes
    n_plane: int  # CPU: entries of one plane, tile * stride


@functools.lru_cache(maxsize=None)
def raster_funcs(cfg: KernelConfig) -> RasterFuncs:
    """The ti.funcs of the task layout, specialised on cfg's tile side, layer count and dtype."""
    tile, layers, real = cfg.tile, n_layers(cfg), real_type(cfg)
    block, stride = tile * tile, tile + LANES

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

    @ti.func
    def plane_index(dy, dx):
        """CPU path: the entry of a band's planes for pixel (y0 + dy, x0 + dx); dy is clamped to
        the tile, which lets LLVM prove a window's lanes consecutive."""
        return ti.min(ti.max(dy, 0), tile - 1) * stride + dx

    @ti.func
    def window(w, rx0, rx1, x0, u, ex, qx, m):
        """CPU path: window w of a box's columns [rx0, rx1] (`box`), LANES columns from
        wx = rx0 + w * LANES. Returns the Gaussian's column factors exl and offsets dxl = px - u
        per lane, the recurrence (ex, qx) advanced past the window, the last lane inside the box
        (lanes j <= cols are) and the window's first column in the band's planes."""
        wx = rx0 + w * LANES
        exl, dxl = ti.Vector([0.0] * LANES, dt=real), ti.Vector([0.0] * LANES, dt=real)
        for j in ti.static(range(LANES)):
            exl[j], dxl[j] = ex, wx + j - u
            ex, qx = ex * qx, qx * m
        return exl, dxl, ex, qx, rx1 - wx, ti.min(ti.max(wx - x0, 0), tile - 1)

    @ti.func
    def lanes_of_row(exl, dxl, ey, dy, recur, inv, direct: ti.template()):
        """CPU path: the factor f such that the Gaussian on lane j of a window's row with factor ey
        and offset dy = py - v is exl[j] * f, or direct[j] * f where the recurrence is off (`box`):
        then `direct` gets the direct exponentials. The lane loop multiplies, so that exl reaches
        it as written once per window, not as eight scalar stores per row (which stall its
        vector load)."""
        f = ey
        if not recur:
            for j in ti.static(range(LANES)):
                direct[j] = ti.exp(-(dxl[j] * dxl[j] + dy * dy) * inv)
            f = 1.0
        return f

    return RasterFuncs(n_tasks, band_of, pixel_of, window, lanes_of_row, plane_index, tile * stride)
