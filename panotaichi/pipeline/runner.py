"""Schedules stage objects over a stream of items: one thread per stage, or all in one thread.

Threaded: a source thread iterates the items, each stage runs in its own thread, and bounded
queues (`queue_size`) join them, so a slow stage back-pressures the ones before it instead of
growing a queue. Sequential: one worker thread runs the source and every stage in order. Both
modes call the very same `Stage.process` through `_call`, so timing, fault injection and the
barrier behave identically; only the scheduling differs.

Load shedding: a stage with `sheds = True` and a `skip(frame)` method, in threaded mode, skips
the frames that newer ones wait behind and processes the newest (the last frame always gets
processed), skipping at most `max_skips` frames in a row when the stage sets it (0: no bound).
The lifting stage does this: on the CPU every stage shares the same cores, so the pipeline only
outruns `--sequential` by doing less of the slowest, least urgent work.

Barrier: after an item for which `barrier(item)` is true, the source emits nothing more until
every stage has finished that item, then calls `on_barrier(item)` (a checkpoint sees a pipeline
with nothing in flight).

Faults: the first exception in any stage sets the stop event; every thread leaves at its next
queue operation; `run` re-raises it in the calling thread as a StageError naming the stage and
the frame. A source that raises ends the stream instead: the frames it gave before are finished
by every stage, then its error is raised the same way. Ctrl-C in the calling thread stops
everything and re-raises KeyboardInterrupt.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable, Iterable, Protocol

from panotaichi.types import Frame

_END = object()  # sentinel: the source is exhausted
_POLL_S = 0.1  # how often a blocked queue operation looks at the stop event


class Stage(Protocol):
    name: str

    def process(self, frame: Frame) -> Frame: ...


class StageError(RuntimeError):
    """A stage raised; `stage`, `frame` (index or None) and the original exception as __cause__."""

    def __init__(self, stage: str, frame: int | None, error: BaseException):
        self.stage, self.frame, self.error = stage, frame, error
        where = f" at frame {frame}" if frame is not None else ""
        super().__init__(f"stage {stage} failed{where}: {type(error).__name__}: {error}")


class InjectedFailure(RuntimeError):
    """Raised by the `pipeline.fail_at` test hook."""


def parse_fail_at(spec: str) -> tuple[str, int] | None:
    """'mapping:5' -> ('mapping', 5); '' -> None."""
    if not spec:
        return None
    stage, _, frame = spec.partition(":")
    try:
        return stage.strip(), int(frame)
    except ValueError:
        from panotaichi.errors import ConfigError

        raise ConfigError(f"pipeline.fail_at {spec!r}: expected STAGE:FRAME, e.g. mapping:5") from None


class Runner:
    def __init__(
        self,
        source: Iterable[Frame],
        stages: list[Stage],
        *,
        sequential: bool = False,
        queue_size: int = 2,
        barrier: Callable[[Frame], bool] | None = None,
        on_barrier: Callable[[Frame], None] | None = None,
        fail_at: tuple[str, int] | None = None,
        stop: threading.Event | None = None,
    ):
        self.source = source
        self.stages = stages
        self.sequential = sequential
        self.queue_size = max(1, queue_size)
        self.barrier = barrier or (lambda f: False)
        self.on_barrier = on_barrier or (lambda f: None)
        self.fail_at = fail_at
        self.stop = stop or threading.Event()  # stages that block on each other watch it too
        self._error: StageError | None = None
        self._source_error: StageError | None = None  # raised once the frames before it are done
        self._err_lock = threading.Lock()
        self._done = 0  # items every stage has finished
        self._done_cv = threading.Condition()

    # ------------------------------------------------------------------ shared by both modes

    def _fail(self, stage: str, frame: Frame | None, e: BaseException) -> None:
        with self._err_lock:
            if self._error is None:
                self._error = StageError(stage, None if frame is None else frame.index, e)
                self._error.__cause__ = e
        self.stop.set()

    def _call(self, stage: Stage, frame: Frame) -> Frame:
        t0 = time.perf_counter()
        if self.fail_at == (stage.name, frame.index):
            raise InjectedFailure(f"pipeline.fail_at={stage.name}:{frame.index}")
        out = stage.process(frame)
        seconds = out.results.seconds
        # A stage that waited on another reports the wait as "<name>_wait", apart from its work.
        seconds[stage.name] = time.perf_counter() - t0 - seconds.get(f"{stage.name}_wait", 0.0)
        return out

    def _next_source(self, it) -> Frame | object:
        t0 = time.perf_counter()
        frame = next(it, _END)
        if frame is not _END:
            frame.results.seconds["reader"] = time.perf_counter() - t0
            if self.fail_at == ("reader", frame.index):
                raise InjectedFailure(f"pipeline.fail_at=reader:{frame.index}")
        return frame

    def _finished_one(self) -> None:
        with self._done_cv:
            self._done += 1
            self._done_cv.notify_all()

    def _wait_drained(self, emitted: int) -> bool:
        with self._done_cv:
            while self._done < emitted and not self.stop.is_set():
                self._done_cv.wait(_POLL_S)
        return not self.stop.is_set()

    # ------------------------------------------------------------------ the two schedules

    def _put(self, q: queue.Queue, item) -> bool:
        while not self.stop.is_set():
            try:
                q.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                pass
        return False

    def _get(self, q: queue.Queue):
        while not self.stop.is_set():
            try:
                return q.get(timeout=_POLL_S)
            except queue.Empty:
                pass
        return _END

    def _source_loop(self, out: queue.Queue) -> None:
        name, frame = "reader", None
        try:
            it = iter(self.source)
            emitted = 0
            while not self.stop.is_set():
                name, frame = "reader", None
                frame = self._next_source(it)
                if frame is _END:
                    break
                if not self._put(out, frame):
                    return
                emitted += 1
                if self.barrier(frame) and self._wait_drained(emitted):
                    name = "checkpoint"
                    self.on_barrier(frame)
            self._put(out, _END)
        except Exception as e:
            if name != "reader":
                self._fail(name, frame if isinstance(frame, Frame) else None, e)
                return
            self._source_failed(e)  # the stages finish the frames already read
            self._put(out, _END)
        except BaseException as e:
            self._fail(name, frame if isinstance(frame, Frame) else None, e)

    def _source_failed(self, e: BaseException) -> None:
        self._source_error = StageError("reader", None, e)
        self._source_error.__cause__ = e

    def _hand_on(self, outq: queue.Queue | None, item) -> bool:
        """Pass an item to the next stage (or count it done after the last); False on stop."""
        if outq is None:
            if item is not _END:
                self._finished_one()
            return True
        return self._put(outq, item)

    def _stage_loop(self, i: int, inq: queue.Queue, outq: queue.Queue | None) -> None:
        stage = self.stages[i]
        sheds = getattr(stage, "sheds", False)
        max_skips = getattr(stage, "max_skips", 0)
        frame = None
        try:
            while True:
                frame = self._get(inq)
                end = frame is _END
                skips = 0
                while sheds and not end and not 0 < max_skips <= skips:  # newer frames wait
                    try:
                        newer = inq.get_nowait()
                    except queue.Empty:
                        break
                    if newer is _END:
                        end = True
                    elif not self._hand_on(outq, stage.skip(frame)):
                        return
                    else:
                        frame, skips = newer, skips + 1
                if frame is not _END:
                    frame = self._call(stage, frame)
                    if not self._hand_on(outq, frame):
                        return
                if end:
                    self._hand_on(outq, _END)
                    return
        except BaseException as e:
            self._fail(stage.name, frame if isinstance(frame, Frame) else None, e)

    def _sequential_loop(self) -> None:
        name, frame = "reader", None
        try:
            it = iter(self.source)
            while not self.stop.is_set():
                name, frame = "reader", None
                frame = self._next_source(it)
                if frame is _END:
                    return
                for stage in self.stages:
                    if self.stop.is_set():
                        return
                    name = stage.name
                    frame = self._call(stage, frame)
                self._finished_one()
                if self.barrier(frame):
                    name = "checkpoint"
                    self.on_barrier(frame)
        except BaseException as e:
            self._fail(name, frame if isinstance(frame, Frame) else None, e)

    def run(self) -> None:
        """Run to the end of the source; raises StageError or KeyboardInterrupt."""
        if self.sequential:
            threads = [threading.Thread(target=self._sequential_loop, name="pipeline", daemon=True)]
        else:
            qs = [queue.Queue(self.queue_size) for _ in self.stages]
            threads = [threading.Thread(target=self._source_loop, args=(qs[0],), name="reader", daemon=True)]
            for i, st in enumerate(self.stages):
                outq = qs[i + 1] if i + 1 < len(self.stages) else None
                threads.append(
                    threading.Thread(target=self._stage_loop, args=(i, qs[i], outq), name=st.name, daemon=True)
                )
        for t in threads:
            t.start()
        interrupted: KeyboardInterrupt | None = None
        for t in threads:
            while t.is_alive():
                try:
                    t.join(_POLL_S)
                except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (signals.Terminated)
                    # Stop at the next queue operation; the threads finish the item in hand.
                    interrupted = interrupted or e
                    self.stop.set()
        if interrupted is not None:
            raise interrupted
        if self._error is not None:
            raise self._error
        if self._source_error is not None:
            raise self._source_error

    @property
    def done(self) -> int:
        return self._done
