"""A census of a running process's memory, taken when `tools/soak.py` asks for one.

`soak.py --census` starts `stream` with this module loaded by a `sitecustomize` (so nothing in the
package changes). A daemon thread waits for request files `DIR/ask-K` and answers each with one
JSON line in `DIR/census.jsonl`:

- `rss_mb`, then `rss_trimmed_mb` after `malloc_trim(0)` hands glibc's free pages back: memory
  the allocator keeps but nothing uses shows up as the difference;
- `heap_used_mb` / `heap_free_mb` from glibc's `mallinfo2` (bytes handed out / held free, over
  every arena and mmapped block);
- `py_objects` (objects the garbage collector tracks) and the live `torch.Tensor` objects it can
  see, with their storage bytes counted once per storage.

A retained per-frame object grows `heap_used_mb` and the counts; allocator growth grows
`heap_free_mb` and the gap that the trim closes.
"""

import ctypes
import gc
import json
import os
import threading
import time
import warnings
from pathlib import Path


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks")
    ] + [("keepcost", ctypes.c_size_t)]


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _tensors() -> tuple[int, float]:
    import sys

    torch = sys.modules.get("torch")
    if torch is None:
        return 0, 0.0
    count, seen, total = 0, set(), 0
    with warnings.catch_warnings():  # isinstance on torch's deprecated module attributes warns
        warnings.simplefilter("ignore")
        objects = [obj for obj in gc.get_objects() if isinstance(obj, torch.Tensor)]
    for obj in objects:
        try:
            if obj.device.type == "cpu":
                count += 1
                storage = obj.untyped_storage()
                if storage.data_ptr() not in seen:
                    seen.add(storage.data_ptr())
                    total += storage.nbytes()
        except Exception:  # tensors being freed, or without storage
            continue
    return count, total / 2**20


def take(libc) -> dict:
    row = {"time": time.time(), "rss_mb": round(_rss_mb(), 1)}
    info = libc.mallinfo2()
    row["heap_used_mb"] = round((info.uordblks + info.hblkhd) / 2**20, 1)
    row["heap_free_mb"] = round(info.fordblks / 2**20, 1)
    row["py_objects"] = len(gc.get_objects())
    row["tensors"], mb = _tensors()
    row["tensor_mb"] = round(mb, 1)
    libc.malloc_trim(0)
    row["rss_trimmed_mb"] = round(_rss_mb(), 1)
    return row


def _serve(folder: Path) -> None:
    libc = ctypes.CDLL("libc.so.6")
    libc.mallinfo2.restype = _MallInfo2
    answered = set()
    while True:
        for ask in sorted(folder.glob("ask-*")):
            if ask.name in answered:
                continue
            answered.add(ask.name)
            row = dict(take(libc), ask=ask.name[4:])
            with open(folder / "census.jsonl", "a") as out:
                out.write(json.dumps(row) + "\n")
        time.sleep(0.5)


def start() -> None:
    folder = os.environ.pop("SOAK_CENSUS_DIR", None)  # popped so that child processes do not answer too
    if folder:
        threading.Thread(target=_serve, args=(Path(folder),), daemon=True, name="soak-census").start()
