"""Stage 2: Gaussian-tile pairs sorted by (tile, depth).

Order: a stable sort of the visible Gaussians by depth, then a stable counting sort by tile (the
tile histogram comes from the projection kernel). Measured on the 2-core CPU, 76.8k Gaussians, one
torch thread: torch.sort of the float depths 7.4 ms, of their int32 bit patterns 1.2 ms (positive
IEEE floats order like their bits, and torch sorts integers by radix), an int64 (tile, rank) key
sort of the 1.5x as many pairs 3.9 ms. So: int bit-pattern depth sort + counting sort by tile.
The scatter is serial on the CPU (it is sub-millisecond and keeps the order stable without a
second sort); on a GPU a serial loop would be slow, so there the pairs get (tile, rank) int64
keys and torch.sort (a CUDA radix sort).
"""


import functools

import taichi as ti
import torch

from panotaichi.kernels.config import KernelConfig


@functools.lru_cache(maxsize=1)
def binning_kernels():
    """(scatter_serial, emit_keys) kernels; integers only, so one compiled pair serves all."""
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    ivec4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)  # one access per rect
    larr1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.kernel
    def scatter_serial(order: iarr1,  # (M,) visible Gaussians front to back
                       rect: ivec4,  # (N,4) tile rectangles
                       tiles_x: ti.i32,
                       cursor: iarr1,  # in/out (T,) next free slot per tile (starts = offsets)
                       pairs: iarr1):  # out (P,) Gaussian id per pair, sorted by (tile, depth)
        ti.loop_config(serialize=True)
        for j in range(order.shape[0]):
            rc = rect[order[j]]
            for ty in range(rc[1], rc[3]):
                for tx in range(rc[0], rc[2]):
                    t = ty * tiles_x + tx
                    pairs[cursor[t]] = order[j]
                    cursor[t] += 1

    @ti.kernel
    def emit_keys(order: iarr1,  # (M,) visible Gaussians front to back
                  offsets: iarr1,  # (M,) exclusive prefix sum of their tile counts
                  rect: ivec4,  # (N,4)
                  tiles_x: ti.i32,
                  keys: larr1,  # out (P,) tile * M + depth rank
                  ids: iarr1):  # out (P,) Gaussian id
        m = order.shape[0]
        for j in range(m):
            g = order[j]
            rc = rect[g]
            k = offsets[j]
            for ty in range(rc[1], rc[3]):
                for tx in range(rc[0], rc[2]):
                    keys[k] = ti.cast(ty * tiles_x + tx, ti.i64) * m + j
                    ids[k] = g
                    k += 1

    return scatter_serial, emit_keys


def depth_order(z: torch.Tensor, rect: torch.Tensor) -> torch.Tensor:
    """(M,) int32 ids of the Gaussians that touch a tile, front to back, ties by index.

    z (N,) depths; rect (N,4) int32 tile rectangles (empty where culled).
    """
    touches = (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1])
    ids = torch.nonzero(touches).flatten()
    zs = z[ids]  # all > NEAR > 0 here, so the bit patterns sort like the values
    bits = zs.view(torch.int32 if zs.dtype == torch.float32 else torch.int64)
    return ids[torch.sort(bits, stable=True).indices].to(torch.int32)


def bin_pairs(cfg: KernelConfig, rect: torch.Tensor, z: torch.Tensor, tile_counts: torch.Tensor,
              tiles_x: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort the Gaussian-tile pairs; returns tile_start (T+1,) int32 and pairs (P,) int32.

    rect (N,4) int32 tile rectangles; z (N,) depths; tile_counts (T,) int32 tile histogram.
    Must run on the Taichi owner thread.
    """
    scatter_serial, emit_keys = binning_kernels()
    tile_start = torch.zeros(tile_counts.shape[0] + 1, dtype=torch.int32, device=z.device)
    tile_start[1:] = torch.cumsum(tile_counts, 0)
    n_pairs = int(tile_start[-1])
    order = depth_order(z, rect)
    pairs = torch.empty(n_pairs, dtype=torch.int32, device=z.device)
    if n_pairs == 0:
        return tile_start, pairs
    if not cfg.gpu:
        scatter_serial(order, rect, tiles_x, tile_start[:-1].clone(), pairs)
        return tile_start, pairs
    counts = ((rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1]))[order.long()]
    offsets = (torch.cumsum(counts, 0) - counts).to(torch.int32)
    keys = torch.empty(n_pairs, dtype=torch.int64, device=z.device)
    emit_keys(order, offsets, rect, tiles_x, keys, pairs)
    # Keys are unique (one per Gaussian and tile), so an unstable sort is still deterministic.
    pairs = pairs[torch.sort(keys).indices]
    return tile_start, pairs
