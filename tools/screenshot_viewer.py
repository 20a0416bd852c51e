"""Screenshot of a recording in the Rerun viewer, without a display.

    .venv/bin/python tools/screenshot_viewer.py RUN/recording.rrd OUT.png [--size 1600x1000]

Runs the viewer headless (`rerun --headless`) and drives it through its gRPC control API. Needs a
Vulkan driver; without a GPU a software one (Debian: `apt-get install mesa-vulkan-drivers`).
Prints each view's load problems, if any, so a broken blueprint shows up here too.
"""

from __future__ import annotations

import argparse
import io
import os
import socket
import subprocess
import time
from pathlib import Path

import rerun_cli
from PIL import Image
from rerun.experimental import ViewerClient


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect_when_loaded(url: str, viewer: subprocess.Popen, timeout_s: float) -> ViewerClient:
    deadline = time.monotonic() + timeout_s
    client = None
    while True:
        if viewer.poll() is not None:
            raise SystemExit(f"error: the headless viewer exited with status {viewer.returncode}")
        try:
            client = client or ViewerClient.connect(url)
            state = client.get_state()
            if state.recordings and not state.loading:
                return client
        except (ConnectionError, TimeoutError):  # the control server is not up, or busy loading
            if time.monotonic() > deadline:
                raise
        if time.monotonic() > deadline:
            raise SystemExit(f"error: the viewer did not finish loading within {timeout_s:.0f} s")
        time.sleep(0.5)


def stable_screenshot(client: ViewerClient, timeout_s: float) -> bytes:
    # Images decode and views lay out asynchronously after the data has arrived: wait until two
    # screenshots a second apart agree.
    deadline = time.monotonic() + timeout_s
    last = client.take_screenshot()
    while time.monotonic() < deadline:
        time.sleep(1.0)
        png = client.take_screenshot()
        if png == last:
            return png
        last = png
    return last


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rrd", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--size", default="1600x1000", help="viewer size in points; the PNG has this many pixels")
    ap.add_argument(
        "--timeout", type=float, default=120.0, help="seconds to wait for loading, and again for a stable picture"
    )
    args = ap.parse_args()
    if not args.rrd.is_file():
        raise SystemExit(f"error: {args.rrd}: no such recording")
    w, h = (int(v) for v in args.size.split("x"))
    # The binary itself, not the .venv/bin/rerun wrapper, so that terminate() reaches the viewer.
    rerun = Path(rerun_cli.__file__).with_name("rerun")
    port = free_port()
    # Fed through stdin the whole recording loads at once; opened as a path it goes through the
    # viewer catalog, which fetches chunks lazily. RUST_LOG=error keeps the software-rasteriser
    # warning toasts out of the picture.
    with args.rrd.open("rb") as rrd:
        viewer = subprocess.Popen(
            [str(rerun), "--headless", "--bind", "127.0.0.1", "--port", str(port), "--window-size", args.size, "-"],
            stdin=rrd,
            stdout=subprocess.DEVNULL,
            env={**os.environ, "RUST_LOG": "error"},
        )
    try:
        client = connect_when_loaded(f"rerun+http://127.0.0.1:{port}/proxy", viewer, args.timeout)
        png = stable_screenshot(client, args.timeout)
        for view in client.get_state().views:
            for report in view.reports:
                print(f"view {view.name!r}: {report}")
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
    # Scale to the requested size (a high-dpi viewer answers with more pixels) and store 256 dithered
    # colours, which keeps a 1600x1000 picture near 120 KB.
    im = Image.open(io.BytesIO(png)).convert("RGB").resize((w, h), Image.LANCZOS)
    im.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.FLOYDSTEINBERG).save(args.out, optimize=True)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
