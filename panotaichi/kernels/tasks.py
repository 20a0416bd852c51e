"""Spreading a CPU kernel's uneven tasks over Taichi's threads.

Taichi 1.7.4 runs a parallel loop whose bound is known only at run time as `threads` equal,
consecutive chunks of at least MIN_CHUNK iterations, one per thread, and ignores
`ti.loop_config(block_dim=...)` there (the compiled loop body computes max(ceil(n / threads),
512) iterations per chunk). So a loop of 300 tile tasks ran on one thread, and one of 1200 ran
the top half of the image on one thread and the bottom half on the other, however uneven
(measured on 2 threads, tasks whose cost grows along the loop: CPU time / wall time 1.00 for
300 tasks, 1.27-1.49 for 600-2400).

The CPU kernels therefore loop over `iterations` = threads * chunk and map iteration i to task
(i % chunk) * threads + i // chunk, skipping the ids past the last task: each thread's chunk
holds every threads-th task, so neighbouring tiles, which cost alike, go to different
threads (same measurement: 1.49 for 300 tasks, 1.96 for 600-2400).
"""

import taichi as ti

MIN_CHUNK = 512  # Taichi 1.7.4's least iterations per thread for a loop with a run-time bound


def spread(n_tasks: int, threads: int) -> tuple[int, int]:
    """(iterations, chunk) of the loop that runs n_tasks tasks interleaved over `threads`."""
    chunk = max(-(-n_tasks // max(1, threads)), MIN_CHUNK)
    return chunk * max(1, threads), chunk


@ti.func
def task_of(i, chunk, threads):
    """The task that loop iteration i runs (>= n_tasks: none)."""
    return (i % chunk) * threads + i // chunk


@ti.func
def chunk_range(c, n, n_chunks):
    """(lo, hi): the items of chunk c when n items are cut into n_chunks consecutive chunks;
    empty for the padding tasks c >= n_chunks of an interleaved loop."""
    lo, hi = 0, 0
    if c < n_chunks:
        lo, hi = c * n // n_chunks, (c + 1) * n // n_chunks
    return lo, hi
