"""Benchmark the SLAM core on a scene: ATE RMSE, worst step error, PSNR, depth L1, seconds per frame.

Two modes:

    # run the core itself (tracking then mapping in one thread), to compare settings quickly
    .venv/bin/python tools/bench_slam.py SCENE [--size 320x240] [--max-frames 300]
        [--budget cpu] [--set tracking.iterations=30 ...] [--gt-poses] [--eval-every 10] [--json OUT.json]

    # score the map of a `panotaichi stream` run folder, also one that was stopped early:
    # RUN/checkpoint.pt's map rendered at the poses it tracked (RUN/config.toml gives the settings)
    .venv/bin/python tools/bench_slam.py SCENE --run RUN [--eval-every 10]

Whole runs with the run folder of FORMATS.md go through `panotaichi stream` + `panotaichi eval`;
the second mode adds PSNR and depth L1 for runs that did not get as far as writing renders.
PSNR and depth L1 are on training views (every --eval-every-th frame) rendered from the final map
at the estimated poses, as SplaTAM reports them; ATE after an SE(3) alignment.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# tools/profile.py would shadow the standard library's `profile` (torch imports cProfile -> profile)
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from panotaichi import backend  # noqa: E402
from panotaichi.config import load_config, parse_set  # noqa: E402
from panotaichi.eval.image import depth_l1, psnr  # noqa: E402
from panotaichi.eval.trajectory import ate_rmse, step_errors  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402
from panotaichi.slam import SlamCore  # noqa: E402


def trajectory_scores(est: list, ref: list) -> dict:
    """ATE RMSE (aligned) and the worst frame-to-frame step error, cm; est, ref lists of c2w (4,4)."""
    if len(ref) != len(est) or len(est) < 3:
        return {"ate_rmse_cm": None, "worst_step_error_cm": None}
    est, ref = np.array(est, dtype=np.float64), np.array(ref, dtype=np.float64)
    ate = ate_rmse(est[:, :3, 3], ref[:, :3, 3])
    return {"ate_rmse_cm": 100 * ate, "worst_step_error_cm": 100 * float(step_errors(est, ref).max())}


def view_scores(core: SlamCore, views: list) -> dict:
    """Mean PSNR (dB) and depth L1 (cm) of the map rendered at [(frame, c2w)]."""
    psnrs, l1s = [], []
    for frame, pose in views:
        out = core.render(pose, layers="color")
        psnrs.append(psnr(out.color.clamp(0, 1).cpu().numpy(), frame.color.astype(np.float32) / 255.0))
        l1s.append(depth_l1(out.depth.cpu().numpy(), frame.depth))
    return {"psnr_db": float(np.mean(psnrs)), "depth_l1_cm": 100 * float(np.mean(l1s)), "views_scored": len(views)}


def score_run(scene_dir: str, run: Path, eval_every: int) -> dict:
    from panotaichi.pipeline.checkpoint import load_checkpoint

    cfg = load_config(run / "config.toml")
    scene = open_scene(scene_dir, cfg.reader)
    core = SlamCore(cfg, scene.intrinsics)
    core.load_state_dict(load_checkpoint(run)["core"])
    done = max(core.poses) + 1
    est, ref, views = [], [], []
    for frame in tqdm(scene, total=min(len(scene), done), desc="score", unit="frame", file=sys.stderr):
        if frame.index >= done:
            break
        pose = core.poses[frame.index]
        est.append(pose)
        if frame.pose_gt is not None:
            ref.append(frame.pose_gt)
        if frame.index % eval_every == 0:
            views.append((frame, pose))
    scene.close()
    return {
        "scene": scene_dir,
        "run": str(run),
        "frames": len(est),
        "gaussians": core.gmap.n,
        **trajectory_scores(est, ref),
        **view_scores(core, views),
    }


def bench(args) -> dict:
    over = parse_set(args.set)
    over.setdefault("reader", {}).update(size=args.size, max_frames=args.max_frames, start=args.start)
    if args.gt_poses:
        over.setdefault("tracking", {})["use_gt_poses"] = True
    scene = open_scene(args.scene, load_config(overrides=over).reader)
    cfg = load_config(preset=args.preset or scene.layout, overrides=over, budget=args.budget)
    core = SlamCore(cfg, scene.intrinsics)
    est, ref, views, t_track, t_map, iters = [], [], [], [], [], []
    t0 = time.perf_counter()
    for frame in tqdm(scene, total=len(scene), desc="slam", unit="frame", file=sys.stderr):
        r = core.track(frame)
        m = core.map(frame, r.pose)
        t_track.append(r.seconds)
        t_map.append(m.seconds)
        iters.append(r.iterations)
        est.append(r.pose)
        if frame.pose_gt is not None:
            ref.append(frame.pose_gt)
        if frame.index % args.eval_every == 0:
            views.append((frame, r.pose))
    wall = time.perf_counter() - t0
    return {
        "scene": args.scene,
        "frames": len(est),
        "size": f"{scene.intrinsics.width}x{scene.intrinsics.height}",
        "settings": args.set,
        "gt_poses": args.gt_poses,
        **trajectory_scores(est, ref),
        **view_scores(core, views),
        "tracking_iterations_per_frame": float(np.mean(iters[1:] or [0])),
        "tracking_s_per_frame": float(np.mean(t_track)),
        "mapping_s_per_frame": float(np.mean(t_map)),
        "wall_s_per_frame": wall / max(len(est), 1),
        "gaussians": core.gmap.n,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--run", type=Path, default=None, help="score this stream run folder's checkpoint instead")
    ap.add_argument("--size", default="")
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--preset", default=None, help="config preset (default: the scene's layout)")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--gt-poses", action="store_true")
    ap.add_argument("--budget", default="paper", choices=["paper", "cpu"], help="under --set, as stream's --budget")
    ap.add_argument("--eval-every", type=int, default=10)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    backend.init(arch=args.arch)
    res = score_run(args.scene, args.run, args.eval_every) if args.run else bench(args)
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
