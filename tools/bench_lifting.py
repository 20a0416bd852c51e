"""Time `PanopticLifter.lift` on a scene: seconds per call after the first.

    .venv/bin/python tools/bench_lifting.py SCENE [--size 320x240] [--frames 5] [--calls 4]
                                            [--set SECTION.FIELD=VALUE ...]

The first --frames frames are mapped at their ground-truth poses with the `cpu` budget; the
lifter then runs on each mapping window in turn (the warm-up is off, so every call does
`panoptic.iterations` steps). The first call compiles the kernels and is not counted; the
table gives each counted call and their median. Compare two versions of the code by running
this for each, alternating, in the same period.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

# tools/profile.py would shadow the standard library's `profile`, which torch.optim imports
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from panotaichi import backend  # noqa: E402
from panotaichi.config import ReaderConfig, apply_overrides, load_config, parse_set  # noqa: E402
from panotaichi.io import detect_layout, open_scene  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--calls", type=int, default=4)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    backend.init(arch="cpu")
    from panotaichi.panoptic import PanopticLifter
    from panotaichi.slam.core import SlamCore

    cfg = load_config(preset=detect_layout(args.scene), budget="cpu")
    cfg = apply_overrides(cfg, {"tracking": {"use_gt_poses": True}, "panoptic": {"warmup_frames": 0}})
    cfg = apply_overrides(cfg, parse_set(args.set))
    with open_scene(args.scene, ReaderConfig(size=args.size, max_frames=max(args.frames, args.calls + 1))) as scene:
        frames = list(scene)
        core = SlamCore(cfg, scene.intrinsics)
        lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
    windows = [core.map(f, core.track(f).pose).window for f in frames]
    lifter.lift(windows[0])
    seconds = []
    for window in windows[1 : args.calls + 1]:
        t0 = time.perf_counter()
        stats = lifter.lift(window)
        seconds.append(time.perf_counter() - t0)
    print(
        f"lift: {' '.join(f'{s:.2f}' for s in seconds)} s/call, median {statistics.median(seconds):.2f} "
        f"({stats.iterations} iterations, {core.gmap.n} Gaussians, {args.size})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
