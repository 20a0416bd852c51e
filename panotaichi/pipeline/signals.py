"""Signals that stop a run: Ctrl-C (SIGINT), SIGTERM (timeout, docker stop, systemd, SLURM) and
SIGHUP (the terminal closed) take the same path, a KeyboardInterrupt, so the run folder is
finished either way."""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

from tqdm import tqdm


STOPPING = (signal.SIGTERM, signal.SIGHUP)  # besides SIGINT, which Python turns into KeyboardInterrupt


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread as Ctrl-C's KeyboardInterrupt is."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signal_name = signal.Signals(signum).name
        self.exit_code = 128 + signum  # what a shell reports for a process the signal ended


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def sigterm_as_interrupt():
    """While inside, SIGTERM and SIGHUP raise Terminated in the main thread (elsewhere: no change)."""
    if not _on_main_thread():
        yield
        return

    def handler(signum, _frame):
        raise Terminated(signum)

    previous = {s: signal.signal(s, handler) for s in STOPPING}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextmanager
def shielded():
    """A second Ctrl-C or SIGTERM while the run folder is being finished is noted, not obeyed."""
    if not _on_main_thread():
        yield
        return
    note = lambda *_: tqdm.write("finishing the run folder, one moment...", file=sys.stderr)  # noqa: E731
    previous = {s: signal.signal(s, note) for s in (signal.SIGINT, *STOPPING)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
