"""Benchmark the SLAM core alone on a scene: ATE RMSE, PSNR, depth L1, seconds per frame, Gaussians.

Loops over the frames itself (tracking then mapping, in one thread), so that variants of the
tracking and mapping settings can be compared quickly; whole runs with the run folder of
FORMATS.md go through `panotaichi stream` + `panotaichi eval` instead.

    .venv/bin/python tools/bench_slam.py SCENE [--size 320x240] [--max-frames 300]
        [--set tracking.iterations=30 ...] [--gt-poses] [--eval-every 10] [--json OUT.json]

PSNR and depth L1 are measured on training views (every --eval-every-th frame) rendered from the
final map at the estimated poses, as SplaTAM reports them; ATE after an SE(3) alignment.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# tools/profile.py would shadow the standard library's `profile` (torch imports cProfile -> profile)
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

import numpy as np
from tqdm import tqdm

from panotaichi import backend
from panotaichi.config import load_config, parse_set
from panotaichi.eval.metrics import ate_rmse, depth_l1, psnr
from panotaichi.io import open_scene
from panotaichi.slam import SlamCore


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--size", default="")
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--preset", default=None, help="config preset (default: the scene's layout)")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--gt-poses", action="store_true")
    ap.add_argument("--eval-every", type=int, default=10)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)

    backend.init(arch=args.arch)
    over = parse_set(args.set)
    over.setdefault("reader", {}).update(size=args.size, max_frames=args.max_frames, start=args.start)
    if args.gt_poses:
        over.setdefault("tracking", {})["use_gt_poses"] = True
    cfg = load_config(overrides=over)
    scene = open_scene(args.scene, cfg.reader)
    cfg = load_config(preset=args.preset or scene.layout, overrides=over)
    core = SlamCore(cfg, scene.intrinsics)
    frames, est, ref, t_track, t_map, iters = [], [], [], [], [], []
    worst_step = 0.0
    t0 = time.perf_counter()
    bar = tqdm(scene, total=len(scene), desc="slam", unit="frame", file=sys.stderr)
    for frame in bar:
        r = core.track(frame)
        m = core.map(frame, r.pose)
        t_track.append(r.seconds)
        iters.append(r.iterations)
        t_map.append(m.seconds)
        est.append(r.pose)
        if frame.pose_gt is not None:
            ref.append(frame.pose_gt)
            if len(ref) > 1:  # frame-to-frame step error: a tracking failure shows as a jump
                d_est = est[-1][:3, 3] - est[-2][:3, 3]
                d_ref = ref[-1][:3, 3] - ref[-2][:3, 3]
                worst_step = max(worst_step, float(np.linalg.norm(d_est - d_ref)))
        if frame.index % args.eval_every == 0:
            frames.append((frame, r.pose))
        if len(ref) == len(est) and len(est) > 2:
            bar.set_postfix(ate_cm=f"{100 * ate_rmse(np.array([p[:3, 3] for p in est]), np.array([p[:3, 3] for p in ref])):.2f}",
                            n=core.gmap.n)
    wall = time.perf_counter() - t0
    psnrs, l1s = [], []
    for frame, pose in frames:
        out = core.render(pose, layers="color")
        psnrs.append(psnr(out.color.clamp(0, 1).cpu().numpy(), frame.color.astype(np.float32) / 255.0))
        l1s.append(depth_l1(out.depth.cpu().numpy(), frame.depth))
    res = {
        "scene": args.scene, "frames": len(est), "size": f"{scene.intrinsics.width}x{scene.intrinsics.height}",
        "settings": args.set, "gt_poses": args.gt_poses,
        "ate_rmse_cm": 100 * ate_rmse(np.array([p[:3, 3] for p in est]), np.array([p[:3, 3] for p in ref]))
        if len(ref) == len(est) else None,
        "worst_step_error_cm": 100 * worst_step,
        "psnr_db": float(np.mean(psnrs)), "depth_l1_cm": 100 * float(np.mean(l1s)),
        "tracking_iterations_per_frame": float(np.mean(iters[1:] or [0])),
        "tracking_s_per_frame": float(np.mean(t_track)), "mapping_s_per_frame": float(np.mean(t_map)),
        "wall_s_per_frame": wall / max(len(est), 1), "gaussians": core.gmap.n,
    }
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
