"""Time mapping calls on a grown map: a `panotaichi stream` run's checkpoint, its last frames.

    .venv/bin/python tools/bench_mapping.py RUN SCENE [--size 320x240] [--window 4] [--calls 5]

The map of RUN/checkpoint.pt (for example the end of a 300-frame run, where mapping is slowest)
is optimised on the window of SCENE's last --window frames at the poses RUN tracked, with the
`cpu` budget's mapping settings (`--set` to change them; pruned by opacity as mapping does, not
by size). The first call compiles the kernels and is not counted; the line gives each counted
call and their median. Compare two versions of the code by running each tree's copy of this,
alternating, in the same period.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

# tools/profile.py would shadow the standard library's `profile`, which torch.optim imports
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from panotaichi import backend  # noqa: E402
from panotaichi.config import ReaderConfig, apply_overrides, load_config, parse_set  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.io import detect_layout, open_scene  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("scene")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--window", type=int, default=4)
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    backend.init(arch="cpu")
    from panotaichi.map import GaussianMap
    from panotaichi.pipeline.checkpoint import load_checkpoint
    from panotaichi.slam.keyframes import view_of
    from panotaichi.slam.mapping import map_window

    data = load_checkpoint(Path(args.run))  # InputError (a UserError) without one
    gmap = GaussianMap(device="cpu")
    gmap.load_state_dict(data["core"]["map"])
    cfg = apply_overrides(load_config(preset=detect_layout(args.scene), budget="cpu"), parse_set(args.set))
    rows = data["rows"][-args.window :]  # (index, name, seconds, c2w) of the last frames tracked
    with open_scene(args.scene, ReaderConfig(size=args.size, start=rows[0][0], max_frames=len(rows))) as scene:
        window = [view_of(f, np.asarray(r[3]), "cpu") for f, r in zip(scene, rows)]
        intr = scene.intrinsics
    gen = torch.Generator().manual_seed(0)
    seconds = []
    for _ in range(args.calls + 1):
        t0 = time.perf_counter()
        map_window(gmap, window, intr, cfg.mapping, float("inf"), gen)
        seconds.append(time.perf_counter() - t0)
    print(
        f"mapping: {' '.join(f'{s:.3f}' for s in seconds[1:])} s/call, median {statistics.median(seconds[1:]):.3f} "
        f"({cfg.mapping.iterations} iterations, {gmap.n} Gaussians, {args.size}, window of {len(window)})"
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as e:
        sys.exit(f"error: {e}")
