"""Score geometric stuff (wall, floor, ceiling from depth alone) against synthetic ground truth.

Makes (or reuses, cached under --cache) a synthetic scene per seed, runs
`panotaichi.segment.stuff.geometric_stuff` on every --every-th frame and prints PQ/SQ/RQ per
class, restricted to the three stuff classes (panopticapi's per-frame matching, void ignored; the
rug is not predicted, so rug pixels labelled floor count against the floor), their mean ("stuff
PQ"), and the median ms per frame at 320x240 and 640x480.

    .venv/bin/python tools/bench_stuff.py                       # 3 seeds x 40 frames
    .venv/bin/python tools/bench_stuff.py --seeds 0 --frames 100 --every 5 --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from panotaichi.config import ReaderConfig, SynthConfig
from panotaichi.eval.panoptic import PanopticAccumulator
from panotaichi.io import open_scene
from panotaichi.segment.stuff import STUFF_NAMES, StuffConfig, geometric_stuff
from panotaichi.synth.generate import synth_scene
from panotaichi.types import Category, PanopticLabels, Segment


def cached_scene(cache: Path, seed: int, frames: int, size: str) -> Path:
    """The synthetic scene of (seed, frames, size) under cache, written on first use."""
    out = cache / f"panotaichi-stuff-s{seed}-n{frames}-{size}"
    if not (out / "panoptic_gt" / "panoptic.json").is_file():
        synth_scene(out, SynthConfig(seed=seed, frames=frames, size=size), progress=True, overwrite=True)
    return out


def to_labels(masks: dict[str, np.ndarray], cat_ids: dict[str, int], categories: dict[int, Category]) -> PanopticLabels:
    """Disjoint {name: (H,W) bool} -> one frame's panoptic labels, one segment per present class."""
    ids = np.zeros(next(iter(masks.values())).shape, np.int32)
    segments = {}
    for k, name in enumerate(STUFF_NAMES, start=1):
        if masks[name].any():
            ids[masks[name]] = k
            segments[k] = Segment(k, cat_ids[name])
    return PanopticLabels(ids, segments, categories)


def noisy(depth: np.ndarray, noise: float, seed: int) -> np.ndarray:
    """depth (H,W) plus seeded Gaussian noise of std noise * z^2 (a structured-light sensor's)."""
    if noise == 0:
        return depth
    rng = np.random.default_rng(seed)
    return np.where(depth > 0, depth + noise * depth**2 * rng.standard_normal(depth.shape), 0).astype(np.float32)


def score(scenes: list[Path], every: int, cfg: StuffConfig, noise: float = 0.0) -> tuple[dict, int]:
    """{name: {"pq","sq","rq",...}} over every `every`-th frame of the scenes (classes never in
    the ground truth nor predicted are left out), and the number of frames scored."""
    total = 0
    for path in scenes:
        with open_scene(path, ReaderConfig(stride=every, prefetch=0)) as scene:
            total += len(scene)
    acc = None
    with tqdm(total=total, desc="stuff", unit="frame") as bar:
        for k, path in enumerate(scenes):
            with open_scene(path, ReaderConfig(stride=every)) as scene:
                cats = scene.categories
                cat_ids = {c.name: c.id for c in cats.values()}
                acc = acc or PanopticAccumulator(cats)
                for f in scene:
                    masks = geometric_stuff(noisy(f.depth, noise, 1000 * k + f.index), f.intrinsics, cfg)
                    acc.update(f.gt_labels, to_labels(masks, cat_ids, cats))
                    bar.update()
    per_class = acc.result()["per_class"]
    names = {c.name: cid for cid, c in acc.counts.categories.items()}
    return {n: per_class[names[n]] for n in STUFF_NAMES if names[n] in per_class}, total


def time_at(path: Path, cfg: StuffConfig, frames: int) -> float:
    """Median ms per frame of geometric_stuff over the first frames of a scene (after a warm-up)."""
    with open_scene(path, ReaderConfig(max_frames=frames, prefetch=0)) as scene:  # no decoding meanwhile
        views = [(f.depth, f.intrinsics) for f in scene]
    geometric_stuff(*views[0], cfg)
    times = []
    for depth, K in views:
        t = time.perf_counter()
        geometric_stuff(depth, K, cfg)
        times.append(1000 * (time.perf_counter() - t))
    return statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="synthetic scene seeds")
    ap.add_argument("--frames", type=int, default=400, help="frames per synthetic sequence")
    ap.add_argument("--every", type=int, default=10, help="score every N-th frame of each sequence")
    ap.add_argument("--size", default="320x240", help="size of the scored scenes, WxH")
    ap.add_argument(
        "--timing-frames",
        type=int,
        default=20,
        help="the first N frames of the first seed are timed, at 320x240 and 640x480",
    )
    ap.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="add depth noise of std NOISE * z^2 to the scored frames (a Kinect v1: about 0.0015)",
    )
    ap.add_argument("--cache", type=Path, default=Path("/tmp"), help="folder holding the generated scenes")
    ap.add_argument("--json", action="store_true", help="print the result as JSON instead of a table")
    args = ap.parse_args(argv)
    cfg = StuffConfig()
    scenes = [cached_scene(args.cache, s, args.frames, args.size) for s in args.seeds]
    per, frames = score(scenes, args.every, cfg, args.noise)
    timing = {
        size: time_at(cached_scene(args.cache, args.seeds[0], args.timing_frames, size), cfg, args.timing_frames)
        for size in ("320x240", "640x480")
    }
    mean = {k: float(np.mean([v[k] for v in per.values()])) if per else 0.0 for k in ("pq", "sq", "rq")}
    if args.json:
        print(
            json.dumps(
                {
                    "per_class": per,
                    "mean": mean,
                    "ms_median": timing,
                    "seeds": args.seeds,
                    "noise": args.noise,
                    "frames_scored": frames,
                },
                indent=2,
            )
        )
        return 0
    print(
        f"seeds {args.seeds}, {frames} frames at {args.size} (every {args.every}th of {args.frames}), "
        f"depth noise {args.noise} z^2"
    )
    print(f"{'class':<10}{'PQ':>7}{'SQ':>7}{'RQ':>7}{'TP':>5}{'FP':>5}{'FN':>5}")
    for name in STUFF_NAMES:
        r = per.get(name)
        if r is None:
            print(f"{name:<10}   not in the ground truth")
            continue
        print(
            f"{name:<10}"
            + "".join(f"{r[k] / 100:7.3f}" for k in ("pq", "sq", "rq"))
            + "".join(f"{r[k]:5d}" for k in ("tp", "fp", "fn"))
        )
    print(f"{'stuff':<10}" + "".join(f"{mean[k] / 100:7.3f}" for k in ("pq", "sq", "rq")))
    print(
        f"ms/frame (median of the first {args.timing_frames} frames of seed {args.seeds[0]}): "
        + ", ".join(f"{size} {v:.1f}" for size, v in timing.items())
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
