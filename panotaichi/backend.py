"""Taichi, initialised once, and the one thread that launches every Taichi kernel.

Taichi is not thread-safe. Every launch goes through `launch(fn, ...)`: called from the owner
thread it runs `fn` at once; called from any other thread (a pipeline stage, the autograd engine)
it hands `fn` to the owner and waits for the result, re-raising its exception.
"""

from __future__ import annotations

import atexit
import os
import queue
import threading
from concurrent.futures import Future
from dataclasses import dataclass

from panotaichi import affinity
from panotaichi.errors import UserError

ARCHES = ("auto", "cpu", "cuda", "vulkan")


@dataclass(frozen=True)
class BackendInfo:
    arch: str  # the arch Taichi runs on: "cpu", "cuda" or "vulkan"
    threads: int  # CPU threads Taichi may use
    device: str  # a readable name of the device
    pinned: bool = False  # Taichi's CPU worker threads are pinned one per core (affinity.py)


_lock = threading.Lock()
_info: BackendInfo | None = None
_owner: threading.Thread | None = None
_jobs: "queue.SimpleQueue[tuple]" = queue.SimpleQueue()


def _owner_loop() -> None:
    while True:
        job = _jobs.get()
        if job is None:  # _shutdown
            return
        fn, args, kwargs, fut = job
        if fut.set_running_or_notify_cancel():
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as e:  # handed back to the caller, which re-raises
                fut.set_exception(e)


def _shutdown() -> None:
    """At interpreter exit: the owner finishes the launches queued so far, then stops. A kernel
    still running while Python tears down can abort the process ("terminate called without an
    active exception", seen once after a Ctrl-C), so the exit waits for it, a minute at most."""
    if _owner is not None and _owner.is_alive() and threading.current_thread() is not _owner:
        _jobs.put(None)
        _owner.join(timeout=60)


def launch(fn, *args, **kwargs):
    """Run fn(*args, **kwargs) on the Taichi owner thread and return its result."""
    if _owner is None:
        init()
    if threading.current_thread() is _owner:
        return fn(*args, **kwargs)
    fut: Future = Future()
    _jobs.put((fn, args, kwargs, fut))
    return fut.result()


def _ti_init(arch: str, threads: int, offline_cache: bool, debug: bool, pin_workers: bool) -> BackendInfo:
    import taichi as ti

    existing = affinity.thread_ids()

    common = dict(
        offline_cache=offline_cache,
        cpu_max_num_threads=threads,
        debug=debug,
        log_level=ti.WARN,
        default_fp=ti.f32,
        default_ip=ti.i32,
    )
    if arch == "cpu":
        ti.init(arch=ti.cpu, **common)
    elif arch == "cuda":
        ti.init(arch=ti.cuda, **common)
    elif arch == "vulkan":
        ti.init(arch=ti.vulkan, **common)
    else:
        # auto: CUDA when there is one, else the CPU. Not ti.gpu: its OpenGL/GLES probe segfaults
        # on machines with Mesa's libraries but no display (Taichi 1.7.4). Not Vulkan unasked:
        # Mesa's software Vulkan (lavapipe) counts as a device, renders slower than the CPU
        # backend, and lacks the 64-bit atomics the STL voxel hash relies on.
        from taichi.lang.misc import is_arch_supported

        ti.init(arch=ti.cuda if is_arch_supported(ti.cuda) else ti.cpu, **common)
    got = ti.lang.impl.current_cfg().arch
    name = {ti.x64: "cpu", ti.arm64: "cpu", ti.cuda: "cuda", ti.vulkan: "vulkan"}.get(got, str(got))
    if arch not in ("auto", name):
        raise UserError(
            f"--arch {arch}: Taichi found no {arch} device on this machine (it would run on {name}); "
            f"use --arch auto or --arch cpu"
        )
    pinned = name == "cpu" and pin_workers and affinity.pin_workers(affinity.thread_ids() - existing, threads)
    device = f"{threads} CPU thread{'s' if threads != 1 else ''}" if name == "cpu" else name
    if pinned:
        device += ", workers pinned one per core"
    if name == "cuda":
        try:
            import torch

            device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cuda"
        except Exception:
            device = "cuda"
    return BackendInfo(arch=name, threads=threads, device=device, pinned=pinned)


def init(
    arch: str = "auto",
    threads: int | None = None,
    offline_cache: bool = True,
    debug: bool = False,
    torch_threads: int | None = 1,
    pin_workers: bool = True,
) -> BackendInfo:
    """Initialise Taichi on `arch` (one of ARCHES) once per process; later calls return the same.

    auto = CUDA when Taichi finds an NVIDIA GPU, else the CPU; Vulkan only when asked for.

    threads: CPU threads for Taichi (default: all cores). torch_threads: intra-op threads for
    torch; 1 by default because torch's own pool fights Taichi's for the same cores (a sort of
    150k keys went from 4 ms to 190 ms with two torch threads beside Taichi on 2 cores).
    pin_workers: on the CPU, pin Taichi's worker threads one per core (see affinity.py).
    """
    global _info, _owner
    if arch not in ARCHES:
        raise ValueError(f"arch must be one of {ARCHES}, not {arch!r}")
    with _lock:
        if _info is not None:
            if arch not in ("auto", _info.arch):
                raise RuntimeError(f"Taichi already runs on {_info.arch}; cannot switch to {arch}")
            return _info
        if torch_threads:
            import torch

            torch.set_num_threads(torch_threads)
        threads = threads or os.cpu_count() or 1
        _owner = threading.Thread(target=_owner_loop, name="taichi-owner", daemon=True)
        _owner.start()
        atexit.register(_shutdown)
        _info = launch(_ti_init, arch, threads, offline_cache, debug, pin_workers)
        return _info


def info() -> BackendInfo:
    """The running backend; initialises the default one on first use."""
    return _info if _info is not None else init()


def torch_device() -> str:
    """The torch device that tensors handed to the kernels should live on."""
    return "cuda" if info().arch == "cuda" else "cpu"
