"""One scene of a batch: `panotaichi stream` in a process of its own, its output in RUN/stream.log.

A process, not a call: each run gets its own Taichi and torch, its own signal handling, and a
crash (a segfault, the OOM killer) costs that scene alone. The Ray task that calls `run_scene`
only waits on it, so stopping it (ray.cancel: a KeyboardInterrupt here) sends the stream SIGTERM,
which stream takes as Ctrl-C: it writes a checkpoint, the trajectory and a complete recording, and
exits 143. SIGTERM rather than SIGINT because a Ray worker's threads block SIGINT, and a child
inherits that.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from panotaichi.batch.plan import RESUME, Job, read_metrics

LOG = "stream.log"
MARK = ".batch-running"  # in the run folder while its task runs: the batch id (the driver counts them)
STOP_GRACE_S = 300  # after SIGTERM, how long the run may take to finish its folder before SIGKILL


def stream_argv(job: Job) -> list[str]:
    """The stream command line of a job (the options passed on come last, so they win)."""
    argv = [
        sys.executable,
        "-m",
        "panotaichi",
        "stream",
        job.scene,
        "--resume" if job.mode == RESUME else "--out",
        job.run_dir,
        "--no-progress",
    ]
    if job.evaluate:
        argv.append("--eval")
    cores = os.cpu_count() or 1
    if job.cpus >= 1:
        argv += ["--threads", str(int(job.cpus))]
    if job.cpus < cores:  # runs share the node: pinning would put every run's workers on the same cores
        argv += ["--set", "backend.pin_workers=false"]
    return argv + list(job.options)


def error_line(log_tail: str, rc: int) -> str:
    """The one-line error of a failed stream: its `error:` line, else the last line it wrote."""
    lines = [ln.strip() for ln in log_tail.splitlines() if ln.strip()]
    for ln in reversed(lines):
        head, sep, msg = ln.partition(" error: ")
        if sep and head.startswith("panotaichi"):
            return msg
    if rc < 0:
        what = f"killed by {signal.Signals(-rc).name}"
    else:
        what = f"exit code {rc}"
    return f"{what}: {lines[-1]}" if lines else what


def run_scene(job: Job) -> dict:
    """Run one job's stream to its end; returns its outcome (plain values):
    name, status (complete | failed | interrupted), rc, error, wall_s, host, metrics."""
    run_dir = Path(job.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    argv = stream_argv(job)
    mark = run_dir / MARK
    mark.write_text(job.batch_id)
    t0, stopped = time.time(), False
    with open(run_dir / LOG, "a") as log:
        start = log.tell()
        log.write(
            f"\n=== batch {job.batch_id} on {socket.gethostname()} at {time.strftime('%Y-%m-%d %H:%M:%S')}: "
            f"{' '.join(argv)}\n"
        )
        log.flush()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            rc = _wait(proc)
        except KeyboardInterrupt:  # the task was cancelled: stop the run as Ctrl-C would
            stopped = True
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
    wall = time.time() - t0
    mark.unlink(missing_ok=True)
    with open(run_dir / LOG) as f:
        f.seek(start)
        tail = f.read()
    metrics = read_metrics(run_dir)
    if metrics is not None and (run_dir / "metrics.json").stat().st_mtime < t0:
        metrics = None  # an earlier attempt's
    if rc == 0 and metrics is not None and metrics.get("status") == "complete":
        status = "complete"
    elif stopped or rc in (130, 143):
        status = "interrupted"
    else:
        status = "failed"
    return {
        "name": job.name,
        "status": status,
        "rc": rc,
        "error": ""
        if status == "complete"
        else (_stopped(metrics) if status == "interrupted" else error_line(tail, rc)),
        "wall_s": wall,
        "host": socket.gethostname(),
        "metrics": metrics,
    }


def _stopped(metrics: dict | None) -> str:
    n = metrics.get("frames") if metrics else None
    done = "" if n is None else f" after {n} frame{'s' if n != 1 else ''}"
    return f"stopped{done}; the same batch command resumes it"


def _wait(proc: subprocess.Popen) -> int:
    # Polled, not proc.wait(): a KeyboardInterrupt from ray.cancel is raised only between Python
    # bytecodes, never inside a blocking waitpid.
    while True:
        rc = proc.poll()
        if rc is not None:
            return rc
        time.sleep(0.2)
