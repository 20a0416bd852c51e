"""Decoding ahead on a background thread, with a bounded queue so memory stays flat."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any

_END = object()


class Prefetcher:
    """Runs `load(item)` for each item on a daemon thread, at most `depth` results ahead of the
    consumer. Iterating yields (item, result, error): a load that raised gives its exception as
    `error` (the consumer decides whether to skip or re-raise, on its own thread); the thread
    stops after the first error that is not an instance of `recoverable`. `close()` stops the
    thread early and joins it.
    """

    def __init__(
        self,
        load: Callable[[Any], Any],
        items: Iterable[Any],
        depth: int,
        recoverable: type[BaseException] | tuple = (),
    ):
        self._load = load
        self._items = items
        self._recoverable = recoverable
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="panotaichi-prefetch", daemon=True)
        self._thread.start()

    def _put(self, x) -> bool:
        # A timed put so that close() is noticed even while the queue is full.
        while not self._stop.is_set():
            try:
                self._queue.put(x, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for item in self._items:
                if self._stop.is_set():
                    return
                try:
                    out = (item, self._load(item), None)
                except BaseException as e:  # handed to the consumer, which re-raises it
                    if not self._put((item, None, e)) or not isinstance(e, self._recoverable):
                        return
                    continue
                if not self._put(out):
                    return
        finally:
            self._put(_END)

    def __iter__(self) -> Iterator[tuple[Any, Any, BaseException | None]]:
        while True:
            x = self._queue.get()
            if x is _END:
                return
            yield x

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def close(self) -> None:
        self._stop.set()
        while True:  # drop what was decoded ahead so the thread is not blocked on a full queue
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._thread.join()

    def __enter__(self) -> "Prefetcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
