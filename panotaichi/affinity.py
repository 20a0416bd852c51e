"""Pinning Taichi's CPU worker threads one per core.

Taichi's thread pool wakes its workers from the launching thread, which then sleeps, and Linux
wakes them both on that thread's core; the second worker moves to the idle core only when the
load balancer runs, about 4 ms later. So a parallel loop shorter than that ran on one core
(figures: docs/PERFORMANCE.md, kernel design). Binning and the projection are such loops, and
every longer kernel lost its first few milliseconds.
"""

import os


def thread_ids() -> set[int]:
    """This process's thread ids (Linux; empty elsewhere)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def _cpu_ns(tid: int) -> int:
    """CPU time a thread of this process has run, in ns (0 if it is gone)."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


def pin_workers(candidates: set[int], threads: int) -> bool:
    """Pin Taichi's CPU worker threads one per core; True if it did. Call on the Taichi owner
    thread, right after ti.init.

    Taichi does not name or expose its threads, so they are found as the threads started by
    ti.init (`candidates`) that gain CPU time while a parallel kernel runs. If that does not
    single out exactly `threads` of them, nothing is pinned.
    """
    import torch

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    candidates &= thread_ids()
    if threads < 2 or len(cpus) < 2 or not candidates:
        return False
    busy, out = _busy_kernel(), torch.ones(1024 * threads)
    busy(out, 0)  # compiles it (on a thread of its own), outside the measurement
    before = {t: _cpu_ns(t) for t in candidates}
    busy(out, 20_000)  # ~40 ms of sqrt per thread
    gained = {t: _cpu_ns(t) - before[t] for t in candidates}
    top = max(gained.values())
    workers = sorted(t for t, ns in gained.items() if top > 0 and ns > 0.5 * top)
    if len(workers) != threads:
        return False
    try:
        for k, tid in enumerate(workers):
            os.sched_setaffinity(tid, {cpus[k % len(cpus)]})
    except OSError:
        return False
    return True


def _busy_kernel():
    import taichi as ti

    @ti.kernel
    def busy(out: ti.types.ndarray(dtype=ti.f32, ndim=1), reps: ti.i32):  # (n,) any values
        for i in range(out.shape[0]):
            x = out[i]
            for _ in range(reps):
                x = ti.sqrt(x + 1.0)
            out[i] = x

    return busy
