"""Time Spatial-Temporal Lifting: ms per call for T frames at 320x240 and 640x480, points/s.

Uses T frames of 7-Scenes redkitchen with its real pseudo-labels when ../shared/data has them
(frames 0, 10, 20, ... at their poses), else a synthetic scene from `panotaichi.synth`, or the
scene folder given with --scene (resized to each size; every --gap-th frame, as above). Prints
the median of --runs calls after one warm-up (which compiles the kernels) of: the whole STL call
(back-projection, hashing, track association, vote, refined labels), its Taichi part alone, and
the same voxel grouping + majority vote done with numpy (np.unique) as a reference point.

    .venv/bin/python tools/bench_stl.py                    # CPU, both sizes, T = 4
    .venv/bin/python tools/bench_stl.py --arch cuda --json
"""

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from panotaichi import backend
from panotaichi.config import ReaderConfig, STLConfig, SynthConfig
from panotaichi.io import open_scene
from panotaichi.stl import SpatialTemporalLifting

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes-redkitchen"


def load_frames(size: str, frames: int, gap: int, tmp: Path, scene: str = ""):
    if scene:
        where, source = Path(scene), Path(scene).name
    elif (SHARED / "panoptic_pred").is_dir():
        where, source = SHARED, "7scenes-redkitchen"
    else:
        from panotaichi.synth.generate import synth_scene

        where = synth_scene(tmp / size, SynthConfig(seed=0, frames=frames * gap, size=size), progress=False)
        source = "synthetic"
    with open_scene(where, ReaderConfig(size=size, stride=gap, max_frames=frames, prefetch=0)) as scene:
        views = [(f, f.pose_gt) for f in scene]
        return views, scene.categories, source


def numpy_reference(views, voxel: float) -> None:
    """Voxel keys by numpy, grouped with np.unique, majority label per voxel: the same work."""
    keys, labels = [], []
    for f, pose in views:
        h, w = f.depth.shape
        r, c = np.mgrid[:h, :w]
        d = f.depth
        intr = f.intrinsics
        cam = np.stack([(c - intr.cx) / intr.fx * d, (r - intr.cy) / intr.fy * d, d], -1).reshape(-1, 3)
        ok = d.reshape(-1) > 0
        world = cam[ok] @ pose[:3, :3].T + pose[:3, 3]
        keys.append(np.floor(world / voxel).astype(np.int64))
        labels.append(f.pseudo_labels.ids.reshape(-1)[ok])
    _, inv = np.unique(np.concatenate(keys), axis=0, return_inverse=True)
    lab = np.concatenate(labels).astype(np.int64)
    _, lab = np.unique(lab, return_inverse=True)
    pair, counts = np.unique(inv.reshape(-1) * (lab.max() + 1) + lab, return_counts=True)
    order = np.lexsort((counts, pair // (lab.max() + 1)))
    vox = (pair // (lab.max() + 1))[order]
    last = np.r_[vox[1:] != vox[:-1], True]
    _ = (pair % (lab.max() + 1))[order][last]


def median_ms(fn, runs: int) -> float:
    fn()  # warm-up: compiles
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu", choices=backend.ARCHES)
    ap.add_argument("--sizes", default="320x240,640x480")
    ap.add_argument("--frames", type=int, default=4, help="T")
    ap.add_argument("--gap", type=int, default=10, help="frames between the T views")
    ap.add_argument("--voxel", type=float, default=STLConfig().voxel_size)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--scene", default="", help="a scene folder with pseudo-labels to take the T frames from")
    args = ap.parse_args(argv)
    info = backend.init(arch=args.arch)
    device = backend.torch_device()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            views, categories, source = load_frames(size, args.frames, args.gap, Path(tmp), args.scene)
            # T-frame STL: a persistent memory would skip the votes of frames it has seen
            cfg = STLConfig(frames=args.frames, voxel_size=args.voxel, persistent=False)
            stl = SpatialTemporalLifting(cfg, categories, device)
            last = {}

            def call():
                last["res"] = stl(views)
                if device == "cuda":
                    torch.cuda.synchronize()

            total = median_ms(call, args.runs)
            kernel = 1000 * last["res"].kernel_seconds
            points = last["res"].points
            ref = median_ms(lambda: numpy_reference(views, args.voxel), max(1, args.runs // 2))
            rows.append(
                {
                    "size": size,
                    "T": args.frames,
                    "source": source,
                    "points": points,
                    "stl_ms": round(total, 2),
                    "taichi_ms": round(kernel, 2),
                    "numpy_ref_ms": round(ref, 2),
                    "points_per_s": round(points / total * 1000),
                    "tracks": len(stl.track_thing),
                }
            )
    meta = {"arch": info.arch, "device": info.device, "machine": platform.processor() or platform.machine()}
    if args.json:
        print(json.dumps({"meta": meta, "rows": rows}, indent=1))
    else:
        print(f"STL on {meta['arch']} ({meta['device']})")
        for r in rows:
            print(
                f"{r['size']:>8} T={r['T']} {r['source']}: {r['points']} points, STL {r['stl_ms']:.1f} ms/call "
                f"(Taichi {r['taichi_ms']:.1f} ms), {r['points_per_s'] / 1e6:.2f} M points/s; "
                f"numpy grouping+vote {r['numpy_ref_ms']:.1f} ms; {r['tracks']} tracks"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
