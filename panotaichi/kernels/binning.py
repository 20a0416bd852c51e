"""Stage 2: Gaussian-tile pairs sorted by (tile, depth), ties by Gaussian index.

CPU path: a stable counting sort of the pairs by tile, in Gaussian index order, then each tile's
list sorted by depth on its own (tile_sort.py). The counting sort is parallel: the Gaussians are
cut into BIN_CHUNKS consecutive chunks; each chunk counts its pairs per tile, an exclusive prefix
sum over (tile, chunk) gives every chunk its own cursor in every tile, and each chunk scatters in
order, so each tile's list comes out in index order. Every pass reads the Gaussians in index
order, one after another, instead of in depth order, where each read was a cache miss (a global
depth sort first cost more than the per-tile sorts: docs/PERFORMANCE.md, kernel design).
The count pass rides in the projection kernel (project.py).

GPU path: a few chunks would leave a GPU idle, so there the visible Gaussians are sorted by depth
with torch.sort, the pairs get (tile, rank) int64 keys and torch.sort (a CUDA radix sort), and
the tile ranges come from searchsorted.
"""

import functools

import taichi as ti
import torch

from panotaichi.kernels.config import BIN_CHUNKS, KernelConfig
from panotaichi.kernels.tasks import chunk_range, spread, task_of
from panotaichi.kernels.tile_sort import tile_sort_kernel


@functools.lru_cache(maxsize=None)
def binning_kernels(dtype: str):
    """(tile_scatter, emit_keys) for float32 or float64 ("f32", "f64") centres."""
    real, key_t = (ti.f32, ti.i32) if dtype == "f32" else (ti.f64, ti.i64)
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    karr1 = ti.types.ndarray(dtype=key_t, ndim=1)
    ivec4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)  # one access per rect
    v3arr1 = ti.types.ndarray(dtype=ti.types.vector(3, real), ndim=1)
    larr1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.kernel
    def tile_scatter(
        rect: ivec4,  # (N,)
        n_tiles: iarr1,  # (N,)
        means: v3arr1,  # (N,3) camera-frame centres: z gives the depth key
        tiles_x: ti.i32,
        n_chunks: ti.i32,
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread
        cursor: iarr1,  # in/out (C*T,): next slot of each chunk in each tile
        keys: karr1,  # out (P,) each pair's depth key, binned by tile
        ids: iarr1,
    ):  # out (P,) each pair's Gaussian id, binned by tile
        n = rect.shape[0]
        n_tiles_total = cursor.shape[0] // n_chunks
        for it in range(iterations):  # one chunk per CPU task, interleaved (tasks.py)
            c = task_of(it, chunk, threads)
            lo, hi = chunk_range(c, n, n_chunks)
            for i in range(lo, hi):
                if n_tiles[i] > 0:
                    rc = rect[i]
                    key = ti.bit_cast(means[i][2], key_t)  # z > NEAR > 0: orders like z
                    for ty in range(rc[1], rc[3]):
                        for tx in range(rc[0], rc[2]):
                            t = c * n_tiles_total + ty * tiles_x + tx
                            q = cursor[t]
                            keys[q] = key
                            ids[q] = i
                            cursor[t] = q + 1

    @ti.kernel
    def emit_keys(
        order: iarr1,  # (M,) visible Gaussians front to back
        offsets: iarr1,  # (M,) exclusive prefix sum of their tile counts
        rect: ivec4,  # (N,)
        tiles_x: ti.i32,
        keys: larr1,  # out (P,) tile * M + depth rank
        ids: iarr1,
    ):  # out (P,) Gaussian id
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

    return tile_scatter, emit_keys


def _gpu_bin_pairs(cfg: KernelConfig, rect, n_tiles, z, n_tiles_total: int, tiles_x: int):
    """The GPU path of bin_pairs (see the module docstring)."""
    emit_keys = binning_kernels(cfg.dtype)[1]
    dev = z.device
    # Only the visible ones are sorted: a SLAM map seen from one of its views is mostly behind
    # or beside the camera. Visible Gaussians have z > NEAR > 0, whose bit patterns sort like
    # the values (and integer sorts are radix sorts).
    ids = (n_tiles > 0).nonzero()[:, 0]
    itype = torch.int32 if z.dtype == torch.float32 else torch.int64
    order = ids[torch.sort(z[ids].view(itype), stable=True).indices].to(torch.int32)
    counts = n_tiles[order.long()]
    ends = torch.cumsum(counts, 0)
    n_pairs = int(ends[-1]) if ends.numel() else 0
    keys = torch.empty(n_pairs, dtype=torch.int64, device=dev)
    pairs = torch.empty(n_pairs, dtype=torch.int32, device=dev)
    if n_pairs:
        emit_keys(order, (ends - counts).to(torch.int32), rect, tiles_x, keys, pairs)
    # Keys are unique (one per Gaussian and tile), so an unstable sort is still deterministic.
    keys, perm = torch.sort(keys)
    bounds = torch.arange(n_tiles_total + 1, device=dev, dtype=torch.int64) * order.shape[0]
    tile_start = torch.searchsorted(keys, bounds).to(torch.int32)
    return tile_start, pairs[perm]


def chunk_counts(cfg: KernelConfig, n_tiles_total: int, threads: int, device):
    """The counting sort's first pass, done by the projection (project.py): returns the zeroed
    table counts (C*T,) int32 it fills (one entry on the GPU path, which does not use it) and
    the chunk schedule (C, iterations, chunk, threads) that it and tile_scatter run on."""
    n_chunks = 1 if cfg.gpu else BIN_CHUNKS
    counts = torch.zeros(n_chunks * n_tiles_total if not cfg.gpu else 1, dtype=torch.int32, device=device)
    return counts, (n_chunks, *spread(n_chunks, threads), threads)


def bin_pairs(
    cfg: KernelConfig,
    rect: torch.Tensor,
    n_tiles: torch.Tensor,
    means: torch.Tensor,
    counts: torch.Tensor,
    sched: tuple,
    n_tiles_total: int,
    tiles_x: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort the Gaussian-tile pairs; returns tile_start (T+1,) int32 and pairs (P,) int32.

    rect (N,4) int32 tile rectangles; n_tiles (N,) int32 tiles in each (0: culled); means (N,3)
    camera-frame centres (contiguous); counts and sched from chunk_counts, counts filled by the
    projection; n_tiles_total = T. Owner thread only.
    """
    if cfg.gpu:
        return _gpu_bin_pairs(cfg, rect, n_tiles, means[:, 2], n_tiles_total, tiles_x)
    tile_scatter, _ = binning_kernels(cfg.dtype)
    dev = means.device
    n_chunks, threads = sched[0], sched[-1]
    flat = counts.view(n_chunks, n_tiles_total).T.reshape(-1)  # tile-major: the pairs' order
    ends = torch.cumsum(flat, 0, dtype=torch.int32)
    cursor = (ends - flat).view(n_tiles_total, n_chunks).T.contiguous()  # (C,T) chunk-major
    tile_start = torch.zeros(n_tiles_total + 1, dtype=torch.int32, device=dev)
    tile_start[:-1] = cursor[0]
    n_pairs = int(ends[-1])
    tile_start[-1] = n_pairs
    pairs = torch.empty(n_pairs, dtype=torch.int32, device=dev)
    if n_pairs:
        # Both halves of keys and ids: the binned pairs, then the per-tile sort's scratch.
        key_dtype = torch.int32 if means.dtype == torch.float32 else torch.int64
        keys = torch.empty(2 * n_pairs, dtype=key_dtype, device=dev)
        ids = torch.empty(2 * n_pairs, dtype=torch.int32, device=dev)
        tile_scatter(rect, n_tiles, means, tiles_x, *sched, cursor.view(-1), keys, ids)
        tile_sort_kernel(key_dtype == torch.int64)(
            tile_start, *spread(n_tiles_total, threads), threads, keys, ids, pairs
        )
    return tile_start, pairs
