"""Test set-up: Taichi on the CPU, the opt-in slow marker, paths to the shared data."""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# CI clones main into a fresh folder with a copy of shared/ beside it.
SHARED_DATA = Path(os.environ.get("PANOTAICHI_SHARED_DATA", ROOT.parent / "shared" / "data"))

# A background job of a non-interactive shell starts with SIGINT ignored, and a child inherits an
# ignored signal through exec: the Ctrl-C tests would then interrupt nothing. A handled one is
# reset to the default in each child, which is what those tests expect.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow") or os.environ.get("PANOTAICHI_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: opt in with --runslow or PANOTAICHI_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu():
    """Every test runs on the CPU backend, as CI has no GPU."""
    from panotaichi import backend

    backend.init(arch=os.environ.get("PANOTAICHI_TEST_ARCH", "cpu"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return SHARED_DATA


def tool_module(name: str):
    """tools/NAME.py imported as module NAME (dataclasses look their module up in sys.modules)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


def require_shared(*parts: str) -> Path:
    """Path under shared/data, or skip the test with the reason when it is not there."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not present: {p}")
    return p


def pytest_sessionfinish(session, exitstatus):
    """A test that left one of rerun's file sinks stuck (a full disk, in process) would hang the
    interpreter's exit in rerun's handlers: fail the session at once, naming the cause."""
    recorder = sys.modules.get("panotaichi.record.rerun_recorder")
    if recorder is not None and recorder.STUCK.is_set():
        print("\nerror: a test left a rerun file sink stuck in this process; run it in a subprocess", file=sys.stderr)
        sys.stderr.flush()
        sys.stdout.flush()
        os._exit(1)
