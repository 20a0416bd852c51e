"""Stage 2, CPU path, second half: each tile's pairs sorted by depth, in place in the tile.

The pairs arrive binned by tile and, within a tile, in Gaussian index order (binning.py), with
each pair's depth key beside it: the bit pattern of its z, which orders like z since a visible
z is > NEAR > 0. A stable sort by key then gives the pinned order, depth with ties by index.

A tile holds a few hundred pairs (470 on average in the 320x240 and 640x480 first frames), whose
key span is 19-23 bits there. Per tile, in the tile's own stretch of the buffers (L1-sized):
- up to SMALL pairs: insertion sort;
- more: one most-significant-digit counting pass on the top DIGIT bits of the span, which leaves
  about two pairs per bucket on a smooth surface; a bucket that still holds more than SMALL
  pairs (a dense cluster beside a far outlier) gets a least-significant-digit radix sort of its
  own span; then one insertion sort over the whole tile mends the small buckets, where few
  inversions are left.
Histograms live on the stack (_count_pass): cheaper than a scratch ndarray or three LSD passes
over every tile (docs/PERFORMANCE.md, kernel design).
"""

import functools

import taichi as ti

from panotaichi.kernels.tasks import task_of

SMALL = 32  # at most this many pairs: insertion sort (about SMALL^2 / 4 moves at worst)
DIGIT = 8  # bits per radix digit: 256 buckets, a 1 KiB histogram on the stack
BUCKETS = 1 << DIGIT


@ti.func
def _insertion(keys: ti.template(), ids: ti.template(), lo, hi):
    """Stable insertion sort of keys[lo:hi], ids moving alongside."""
    for j in range(lo + 1, hi):
        k, g = keys[j], ids[j]
        q = j
        while q > lo and keys[q - 1] > k:
            keys[q], ids[q] = keys[q - 1], ids[q - 1]
            q -= 1
        keys[q], ids[q] = k, g


@ti.func
def _span(keys: ti.template(), lo, hi):
    """(min, max) of keys[lo:hi], hi > lo."""
    kmin = keys[lo]
    kmax = kmin
    for j in range(lo + 1, hi):
        kmin = ti.min(kmin, keys[j])
        kmax = ti.max(kmax, keys[j])
    return kmin, kmax


@ti.func
def _bits(span):
    """Bits needed to write span >= 0 (0 for 0); stops before any shift by the key width."""
    b = 0
    while span >> b > 0:
        b += 1
    return b


@ti.func
def _count_pass(keys: ti.template(), ids: ti.template(), src, dst, lo, hi, kmin, shift, mask):
    """One stable counting pass by digit ((key - kmin) >> shift) & mask, from buffer offset src
    to dst over [lo, hi). Returns the histogram turned into each bucket's end (absolute index).

    The histogram is a local array, not a slice of a scratch ndarray: Taichi must reload an
    ndarray's address after every store that may alias it, and the sort got 1.4x faster
    (per-tile sort at 320x240: 1.68 -> 1.19 ms)."""
    hist = ti.Vector([0] * BUCKETS, dt=ti.i32)
    for j in range(lo, hi):
        hist[ti.cast(((keys[src + j] - kmin) >> shift) & mask, ti.i32)] += 1
    total = lo
    for d in range(BUCKETS):
        n = hist[d]
        hist[d] = total
        total += n
    for j in range(lo, hi):
        k = keys[src + j]
        d = ti.cast(((k - kmin) >> shift) & mask, ti.i32)
        q = hist[d]
        keys[dst + q], ids[dst + q] = k, ids[src + j]
        hist[d] = q + 1
    return hist


@functools.lru_cache(maxsize=None)
def tile_sort_kernel(key64: bool):
    """The per-tile sort; int32 keys (float32 depths) or int64 keys (float64 depths)."""
    key_t = ti.i64 if key64 else ti.i32
    iarr1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    karr1 = ti.types.ndarray(dtype=key_t, ndim=1)

    @ti.kernel
    def tile_sort(
        tile_start: iarr1,  # (T+1,)
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread over tiles
        keys: karr1,  # (2P,) in: [0, P) depth keys binned by tile; [P, 2P) scratch
        ids: iarr1,  # (2P,) in: [0, P) the pairs' Gaussian ids; [P, 2P) scratch
        pairs: iarr1,
    ):  # out (P,) ids sorted by (tile, depth, id)
        n_tiles = tile_start.shape[0] - 1
        p = keys.shape[0] // 2
        mask = ti.cast(BUCKETS - 1, key_t)
        for it in range(iterations):  # one tile per task, interleaved (tasks.py)
            t = task_of(it, chunk, threads)
            if t < n_tiles:
                start, end = tile_start[t], tile_start[t + 1]
                if end - start <= SMALL:
                    _insertion(keys, ids, start, end)
                    for j in range(start, end):
                        pairs[j] = ids[j]
                else:
                    kmin, kmax = _span(keys, start, end)
                    bits = _bits(kmax - kmin)
                    # MSD pass into the scratch half, on the span's top DIGIT bits.
                    ends = _count_pass(keys, ids, 0, p, start, end, kmin, ti.max(bits - DIGIT, 0), mask)
                    lo = start
                    for d in range(BUCKETS):
                        hi = ends[d]
                        if hi - lo > SMALL:  # crowded bucket: LSD passes over its own span
                            bmin, bmax = _span(keys, p + lo, p + hi)
                            s = 1  # the half holding the bucket
                            for pss in range((_bits(bmax - bmin) + DIGIT - 1) // DIGIT):
                                _count_pass(keys, ids, s * p, (1 - s) * p, lo, hi, bmin, pss * DIGIT, mask)
                                s = 1 - s
                            if s == 0:
                                for j in range(lo, hi):
                                    keys[p + j], ids[p + j] = keys[j], ids[j]
                        lo = hi
                    _insertion(keys, ids, p + start, p + end)
                    for j in range(start, end):
                        pairs[j] = ids[p + j]

    return tile_sort
