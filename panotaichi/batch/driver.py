"""Ray: a local instance or a cluster, one task per scene, progress as they finish, Ctrl-C.

Every Ray call of panotaichi is here. A task asks Ray for the job's CPUs and GPUs (Ray sets
CUDA_VISIBLE_DEVICES for it, which the stream process inherits) and is never retried by Ray:
a rerun of the batch resumes what stopped.
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from panotaichi.batch.plan import Job
from panotaichi.batch.task import MARK, STOP_GRACE_S, run_scene
from panotaichi.errors import UserError

INSTALL = "pip install 'panotaichi[batch]'"


def import_ray():
    try:
        import ray
    except ImportError as e:
        raise UserError(f"the batch command needs Ray, which is not installed ({e}): {INSTALL}") from None
    return ray


def _host_port(address: str) -> tuple[str, int]:
    """host and port of a Ray address (`host:port`, `ray://host:port`; Ray's default ports)."""
    client = address.startswith("ray://")
    rest = address.removeprefix("ray://")
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, "10001" if client else "6379"
    try:
        return host.strip("[]") or "127.0.0.1", int(port)
    except ValueError:
        raise UserError(f"--ray {address!r}: expected auto, HOST:PORT or ray://HOST:PORT") from None


def connect(address: str) -> bool:
    """Start a local Ray (`auto`) or join the cluster at `address`; True when this call started
    Ray (and so must shut it down). A cluster that does not answer is a one-line UserError."""
    ray = import_ray()
    if ray.is_initialized():  # already connected (a notebook, a test): use that
        return False
    quiet = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING, configure_logging=True)
    if address == "auto":
        ray.init(address="local", **quiet)
        return True
    host, port = _host_port(address)
    try:
        socket.create_connection((host, port), timeout=5).close()
    except OSError as e:
        raise UserError(
            f"the Ray cluster at {address} does not answer ({e.strerror or e}); start its head "
            f"with `ray start --head` or pass --ray auto for a local Ray"
        ) from None
    quiet.pop("include_dashboard")
    try:
        ray.init(address=address, **quiet)
    except Exception as e:  # Ray raises ConnectionError, RuntimeError, ... with long texts
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"could not join the Ray cluster at {address}: {first}") from None
    return True


def check_resources(cpus: float, gpus: float) -> str:
    """A UserError when no node of the cluster has what one run asks for (Ray would wait forever);
    else a short description of the cluster."""
    ray = import_ray()
    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    most_cpu = max((n.get("CPU", 0) for n in nodes), default=0)
    most_gpu = max((n.get("GPU", 0) for n in nodes), default=0)
    if cpus > most_cpu:
        raise UserError(
            f"--cpus-per-run {cpus:g}: no node of the Ray cluster has that many CPUs (at most {most_cpu:g})"
        )
    if gpus > most_gpu:
        raise UserError(
            f"--gpus-per-run {gpus:g}: no node of the Ray cluster has that many GPUs (at most {most_gpu:g})"
        )
    total = ray.cluster_resources()
    return (
        f"{len(nodes)} node{'s' if len(nodes) != 1 else ''}, {total.get('CPU', 0):g} CPUs, {total.get('GPU', 0):g} GPUs"
    )


def shutdown() -> None:
    import_ray().shutdown()


def _running(jobs: dict, pending: set) -> int:
    """Jobs whose task has started: its run folder holds this batch's mark."""
    n = 0
    for ref in pending:
        mark = Path(jobs[ref].run_dir) / MARK
        try:
            n += mark.read_text() == jobs[ref].batch_id
        except OSError:
            pass
    return n


_caught: list[str] = []  # the name of the signal that stopped the batch (Ray's calls may rewrap the exception)


def _stop_on(*signums) -> dict:
    """SIGTERM / SIGHUP raise KeyboardInterrupt (once) in the main thread, as Ctrl-C does;
    returns the handlers to restore."""

    def handler(signum, _frame):
        for s in signums:  # once: a second one while stopping is ignored
            signal.signal(s, signal.SIG_IGN)
        _caught.append(signal.Signals(signum).name)
        raise KeyboardInterrupt(_caught[-1])

    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: signal.signal(s, handler) for s in signums}


def run_jobs(
    jobs: list[Job],
    on_result: Callable[[Job, dict], None],
    done0: int = 0,
    total: int | None = None,
    progress: bool = True,
) -> tuple[list[dict], bool]:
    """Run the jobs as Ray tasks; `on_result(job, result)` as each ends. Returns the results and
    whether Ctrl-C (or SIGTERM / SIGHUP) stopped the batch: then the running scenes were stopped
    as Ctrl-C stops a stream, and those not started have the status "not started"."""
    batch = _Tasks(jobs, on_result, done0, len(jobs) + done0 if total is None else total, progress)
    _caught.clear()
    previous = _stop_on(signal.SIGTERM, signal.SIGHUP)  # SLURM, timeout, a closed terminal: as Ctrl-C
    try:
        try:
            batch.wait()
            return batch.results, False
        except KeyboardInterrupt:
            what = f"terminated ({_caught[-1]})" if _caught else "interrupted"
            tqdm.write(
                f"{what}: stopping {batch.running()} running scenes (each writes its checkpoint first); "
                f"Ctrl-C again to kill them",
                file=sys.stderr,
            )
        batch.stop()
        return batch.results, True
    finally:
        batch.bar.close()
        for s, h in previous.items():
            signal.signal(s, h)


class _Tasks:
    """The batch's Ray tasks, their results as they end, the progress bar."""

    def __init__(self, jobs, on_result, done0: int, total: int, progress: bool):
        self.ray = ray = import_ray()
        task = ray.remote(run_scene)
        self.jobs = {
            task.options(num_cpus=j.cpus, num_gpus=j.gpus, max_retries=0, name=f"stream {j.name}").remote(j): j
            for j in jobs
        }
        self.pending, self.results, self.on_result = set(self.jobs), [], on_result
        self.done, self.failed = done0, 0
        self.bar = tqdm(
            total=total,
            initial=done0,
            desc="batch",
            unit="scene",
            file=sys.stderr,
            disable=not progress,
            dynamic_ncols=True,
        )

    def running(self) -> int:
        return _running(self.jobs, self.pending)

    def _finish(self, ref, result: dict) -> None:
        self.pending.discard(ref)
        self.results.append(result)
        self.done += result["status"] == "complete"
        self.failed += result["status"] == "failed"
        self.bar.update(1)
        self.on_result(self.jobs[ref], result)

    def _collect(self, ready) -> None:
        for ref in ready:
            name = self.jobs[ref].name
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.TaskCancelledError:
                result = {"name": name, "status": "not started", "error": "the batch was stopped first"}
            except Exception as e:  # the worker died (OOM killer, a node lost): the run folder keeps what it did
                text = str(e).strip().splitlines()
                result = {
                    "name": name,
                    "status": "failed",
                    "error": f"the Ray task failed: {type(e).__name__}" + (f": {text[-1]}" if text else ""),
                }
            self._finish(ref, result)

    def wait(self) -> None:
        while self.pending:
            ready, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=1.0)
            self._collect(ready)
            self.bar.set_postfix_str(f"done {self.done}, running {self.running()}, failed {self.failed}", refresh=True)

    def stop(self) -> None:
        """Cancel every task (a running one stops its stream as Ctrl-C would) and wait for them;
        Ctrl-C again kills them."""
        for ref in self.pending:
            self.ray.cancel(ref)
        deadline = time.time() + STOP_GRACE_S + 30
        try:
            while self.pending and time.time() < deadline:
                ready, _ = self.ray.wait(list(self.pending), num_returns=len(self.pending), timeout=1.0)
                self._collect(ready)
        except KeyboardInterrupt:
            for ref in self.pending:
                self.ray.cancel(ref, force=True)
        for ref in list(self.pending):
            self._finish(ref, {"name": self.jobs[ref].name, "status": "interrupted", "error": "killed while stopping"})
