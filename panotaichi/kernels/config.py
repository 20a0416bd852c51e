"""Constants of the splatting math (docs/MATH.md) and the frozen config that keys every compiled kernel.

The constants are the 3DGS conventions; the tests check the kernels against the dense
twin (reference.py), which reads the same constants, so a change here changes both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

NEAR = 0.01  # a Gaussian renders only when its camera-frame z > NEAR
ALPHA_MAX = 0.99  # alpha is clamped here so that 1 - alpha never reaches 0 (backward divides by it)
ALPHA_MIN = 1.0 / 255.0  # a pair with alpha below this contributes nothing (8-bit invisible)
T_MIN = 1e-4  # a pixel stops before the Gaussian that would bring T below this
LOG_255 = math.log(255.0)  # culling radius r2d*sqrt(2*ln(255*o)) = r2d*sqrt(2*(ln o + LOG_255))
# The culling radius is grown by this relative margin (plus CULL_PAD pixels) so that rounding in
# sqrt/exp never drops a pixel whose alpha is >= ALPHA_MIN; the kernels still test alpha exactly.
CULL_MARGIN = 1e-4
CULL_PAD = 1e-3
# Below this screen radius (pixels) the CPU kernels evaluate exp per pixel instead of the
# separable recurrence (raster_common.box): its ratio factor grows like exp(3.4 / r) and must stay
# far from float32 overflow (exp(88)); at 0.25 it is at most exp(14).
RECUR_MIN_R = 0.25

# Packed records (vector ndarrays; the last axis of the torch tensors):
GDATA = 9  # per layer and Gaussian: u, v, z, r2d, cull, opacity, value0..2
GOUT = 8  # per layer and Gaussian, screen-space grads: du, dv, dz, dr2d, dopacity, dvalue0..2
FSTATE = 7  # per layer and pixel, forward: T, value0..2, alpha, depth, last
BSTATE = 8  # per layer and pixel, backward: T, suffix, dvalue0..2, dalpha, ddepth, last
# Their slots by name; the kernels index the records with these (compile-time ints).
G_U, G_V, G_Z, G_R2D, G_CULL, G_OPACITY, G_C0, G_C1, G_C2 = range(GDATA)
O_DU, O_DV, O_DZ, O_DR2D, O_DOPACITY, O_DC0, O_DC1, O_DC2 = range(GOUT)
F_T, F_C0, F_C1, F_C2, F_ALPHA, F_DEPTH, F_LAST = range(FSTATE)
B_T, B_SUFFIX, B_DC0, B_DC1, B_DC2, B_DALPHA, B_DDEPTH, B_LAST = range(BSTATE)
R_X0, R_Y0, R_X1, R_Y1 = range(4)  # a Gaussian's tiles: [x0, x1) x [y0, y1) in tile units
# "last" is the tile-local index of the Gaussian a pixel stopped before, stored as a float (exact
# below 2^24); NOT_STOPPED marks a pixel that never stopped. Tiles may hold fewer pairs than this.
NOT_STOPPED = float(2**24)

# Chunks of the CPU counting sort by tile (binning.py): enough to keep 2-16 threads busy and
# balanced, few enough that the (chunks x tiles) count table stays small.
BIN_CHUNKS = 32

# Columns of a box row the CPU kernels do at once (raster_common.py): one AVX2 register of float32.
LANES = 8
TILE = 16  # tile side in pixels: 256 threads per GPU block, a 1 KiB float plane per CPU tile
# The CPU kernels run one task per layer and row band of a tile, and cut tiles into row bands
# only where an image has fewer tasks than MIN_CPU_TASKS, so that each thread's share of the
# interleaved loop (tasks.py) still holds enough tasks to even out. Bands are not free: each
# walks its tile's whole list and sets up its own box per Gaussian, and a Gaussian split over
# bands needs atomic adds (two bands were slower at 320x240: docs/PERFORMANCE.md, kernel design).
MIN_CPU_TASKS = 128
LAYERS = ("both", "color", "semantic")  # values of render(..., layers=)


@dataclass(frozen=True)
class KernelConfig:
    """Everything a compiled kernel specialises on; one compiled set per distinct value.

    dtype: "f32" or "f64" (float64 is for gradcheck). gpu: the per-pixel SIMT path instead of the
    CPU per-Gaussian path. color / semantic: which layers are rendered (the other is compiled out).
    grad_appearance: backward also accumulates the rgb/opacity/sem/sem_opacity gradients;
    tracking needs only the geometric ones (u, v, z, r2d), so it compiles them out.
    tile: tile side in pixels (tile*tile threads per GPU block).
    """

    dtype: str = "f32"
    gpu: bool = False
    color: bool = True
    semantic: bool = True
    grad_appearance: bool = True
    tile: int = TILE
