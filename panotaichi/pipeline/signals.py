"""Signals that stop a run: Ctrl-C (SIGINT) and SIGTERM (timeout, docker stop, systemd, SLURM) take
the same path, a KeyboardInterrupt, so the run folder is finished either way."""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

from tqdm import tqdm


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C's KeyboardInterrupt is."""

    exit_code = 143  # 128 + SIGTERM, what a shell reports for a process the signal ended


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def sigterm_as_interrupt():
    """While inside, SIGTERM raises Terminated in the main thread (elsewhere: no change)."""
    if not _on_main_thread():
        yield
        return

    def handler(*_):
        raise Terminated("SIGTERM")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def shielded():
    """A second Ctrl-C or SIGTERM while the run folder is being finished is noted, not obeyed."""
    if not _on_main_thread():
        yield
        return
    note = lambda *_: tqdm.write("finishing the run folder, one moment...", file=sys.stderr)  # noqa: E731
    previous = {s: signal.signal(s, note) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
