"""Stage 2: Gaussian-tile pairs sorted by (tile, depth).

Order: a stable sort of the visible Gaussians by depth, then a stable counting sort of their
pairs by tile. Measured on the 2-core CPU, 76.8k Gaussians, one torch thread: torch.sort of the
float depths 7.4 ms, of their int32 bit patterns 1.2 ms (positive IEEE floats order like their
bits, and torch sorts integers by radix), an int64 (tile, rank) key sort of the 1.5x as many pairs
3.9 ms. So: bit-pattern depth sort, then the counting sort.

The counting sort is parallel and stable: the depth-ordered Gaussians are cut into BIN_CHUNKS
consecutive chunks; each chunk counts its pairs per tile, an exclusive prefix sum over (tile,
chunk) gives every chunk its own cursor in every tile, and each chunk scatters in order. A serial
scatter cost 1.8 ms at 76.8k and grew to ~7 ms at 640x480, which broke the binning budget.
On a GPU a few chunks would leave it idle, so there the pairs get (tile, rank) int64 keys and
torch.sort (a CUDA radix sort), and the tile ranges come from searchsorted.
"""

import functools

import taichi as ti
import torch

from panotaichi.kernels.config import BIN_CHUNKS, KernelConfig
from panotaichi.kernels.tasks import spread, task_of


@functools.lru_cache(maxsize=1)
def binning_kernels():
    """(chunk_count, chunk_scatter, emit_keys); integers only, so one compiled set serves all."""
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    ivec4 = ti.types.ndarray(dtype=ti.types.vector(4, ti.i32), ndim=1)  # one access per rect
    larr1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.kernel
    def chunk_count(ids: larr1,  # (M,) the visible Gaussians, by index
                    perm: larr1,  # (M,) their front-to-back order: ids[perm[j]] is j-th nearest
                    rect: ivec4,  # (N,) tile rectangles tx0, ty0, tx1, ty1
                    tiles_x: ti.i32,
                    n_chunks: ti.i32,
                    iterations: ti.i32, chunk: ti.i32, threads: ti.i32,  # tasks.spread
                    order: iarr1,  # out (M,) ids[perm]: Gaussian ids front to back
                    rect_o: ivec4,  # out (M,) rect[order], for the scatter to read in order
                    counts: iarr1):  # out (C*T,) zeroed: pairs per chunk and tile, chunk-major
        m = ids.shape[0]
        n_tiles = counts.shape[0] // n_chunks
        for it in range(iterations):  # one chunk per CPU task, interleaved (tasks.py)
            c = task_of(it, chunk, threads)
            for j in range(c * m // n_chunks, (c + 1) * m // n_chunks if c < n_chunks else 0):
                g = ti.cast(ids[perm[j]], ti.i32)
                rc = rect[g]
                order[j] = g
                rect_o[j] = rc
                for ty in range(rc[1], rc[3]):
                    for tx in range(rc[0], rc[2]):
                        t = c * n_tiles + ty * tiles_x + tx
                        counts[t] = counts[t] + 1  # chunk-private: no atomic needed

    @ti.kernel
    def chunk_scatter(order: iarr1,  # (M,)
                      rect: ivec4,  # (M,) in depth order
                      tiles_x: ti.i32,
                      n_chunks: ti.i32,
                      iterations: ti.i32, chunk: ti.i32, threads: ti.i32,  # tasks.spread
                      cursor: iarr1,  # in/out (C*T,): next slot of each chunk in each tile
                      pairs: iarr1):  # out (P,) Gaussian ids sorted by (tile, depth)
        m = order.shape[0]
        n_tiles = cursor.shape[0] // n_chunks
        for it in range(iterations):  # one chunk per CPU task, interleaved (tasks.py)
            c = task_of(it, chunk, threads)
            for j in range(c * m // n_chunks, (c + 1) * m // n_chunks if c < n_chunks else 0):
                g = order[j]
                rc = rect[j]
                for ty in range(rc[1], rc[3]):
                    for tx in range(rc[0], rc[2]):
                        t = c * n_tiles + ty * tiles_x + tx
                        pairs[cursor[t]] = g
                        cursor[t] = cursor[t] + 1

    @ti.kernel
    def emit_keys(order: iarr1,  # (M,) visible Gaussians front to back
                  offsets: iarr1,  # (M,) exclusive prefix sum of their tile counts
                  rect: ivec4,  # (N,)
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

    return chunk_count, chunk_scatter, emit_keys


def depth_ranks(z: torch.Tensor, n_tiles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Gaussians that touch a tile and their order front to back (ties by index):
    ids (M,) int64 and perm (M,) int64, so that ids[perm] runs front to back.

    z (N,) depths; n_tiles (N,) tiles each Gaussian touches (0 where culled).
    """
    itype = torch.int32 if z.dtype == torch.float32 else torch.int64
    # Only the visible ones are sorted: a SLAM map seen from one of its views is mostly
    # behind or beside the camera (a third of 300k visible, sort 9 -> 3 ms). Visible Gaussians
    # have z > NEAR > 0, whose bit patterns sort like the values.
    ids = (n_tiles > 0).nonzero()[:, 0]
    return ids, torch.sort(z[ids].view(itype), stable=True).indices


def bin_pairs(cfg: KernelConfig, rect: torch.Tensor, n_tiles: torch.Tensor, z: torch.Tensor,
              n_tiles_total: int, tiles_x: int, threads: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort the Gaussian-tile pairs; returns tile_start (T+1,) int32 and pairs (P,) int32.

    rect (N,4) int32 tile rectangles; n_tiles (N,) int32 tiles in each; z (N,) depths;
    n_tiles_total = T; threads: Taichi's CPU threads. Owner thread only.
    """
    chunk_count, chunk_scatter, emit_keys = binning_kernels()
    dev = z.device
    ids, perm = depth_ranks(z, n_tiles)
    if cfg.gpu:
        order = ids[perm].to(torch.int32)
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
    m = ids.shape[0]
    n_chunks = max(1, min(BIN_CHUNKS, m))
    sched = (*spread(n_chunks, threads), threads)
    # The count pass gathers the ids and rectangles into depth order as it reads them, so the
    # scatter reads them sequentially (reading rect[order[j]] in both passes was a cache miss
    # per Gaussian: 6 ms of count at 640x480); torch's gathers did the same in 7 ms there.
    order = torch.empty(m, dtype=torch.int32, device=dev)
    rect_o = torch.empty(m, 4, dtype=torch.int32, device=dev)
    counts = torch.zeros(n_chunks * n_tiles_total, dtype=torch.int32, device=dev)
    if m:
        chunk_count(ids, perm, rect, tiles_x, n_chunks, *sched, order, rect_o, counts)
    flat = counts.view(n_chunks, n_tiles_total).T.reshape(-1)  # tile-major: the pairs' order
    ends = torch.cumsum(flat, 0, dtype=torch.int32)
    cursor = (ends - flat).view(n_tiles_total, n_chunks).T.contiguous()  # (C,T) chunk-major
    tile_start = torch.zeros(n_tiles_total + 1, dtype=torch.int32, device=dev)
    tile_start[:-1] = cursor[0]
    tile_start[-1] = int(ends[-1])
    pairs = torch.empty(int(ends[-1]), dtype=torch.int32, device=dev)
    if pairs.numel():
        chunk_scatter(order, rect_o, tiles_x, n_chunks, *sched, cursor.view(-1), pairs)
    return tile_start, pairs
