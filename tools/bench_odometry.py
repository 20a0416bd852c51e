"""The RGB-D odometry alone along a scene: each pose predicted from the poses it predicted before.

    .venv/bin/python tools/bench_odometry.py SCENE [--size 320x240] [--max-frames 300]
        [--anchor-every 1 5 ...] [--method point_to_plane]

For each --anchor-every value, slam/odometry.py's FrameOdometry runs over the frames with the
first at its true pose and every later one settled at the odometry's own prediction (constant
velocity's guess where ICP fails, and as the expectation the reference frame's registration is
checked against), as tracking with no steps against the map would. Prints, per value, the ATE
(after an SE(3) alignment), the worst and median frame-to-frame step error, the registrations to
the reference that were refused, the frames with no prediction, and milliseconds per frame.
Needs open3d and a scene with ground-truth poses.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from panotaichi.config import ReaderConfig  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.eval.trajectory import ate_rmse, step_errors  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402
from panotaichi.slam.pose import constant_velocity  # noqa: E402


def chain(frames: list, intr, anchor_every: int, method: str) -> dict:
    """The odometry's poses along `frames` (each with pose_gt) and their scores."""
    from panotaichi.slam.odometry import FrameOdometry

    odo = FrameOdometry(intr, method, anchor_every)
    poses, missed, t0 = [], 0, time.perf_counter()
    for f in tqdm(frames, desc=f"anchor every {anchor_every}", unit="frame", leave=False):
        expected = constant_velocity(poses[-2], poses[-1]) if len(poses) >= 2 else None
        pose = odo.predict(f, expected)
        if pose is None:
            missed += bool(poses)
            pose = f.pose_gt if not poses else (expected if expected is not None else poses[-1])
        odo.settle(pose)
        poses.append(pose)
    est, ref = np.array(poses), np.array([f.pose_gt for f in frames])
    steps = step_errors(est, ref) * 100
    return {
        "anchor_every": anchor_every,
        "ate_cm": ate_rmse(est[:, :3, 3], ref[:, :3, 3]) * 100,
        "worst_step_cm": float(steps.max()),
        "worst_at": int(steps.argmax()) + 1,
        "median_step_cm": float(np.median(steps)),
        "refused": odo.refused,
        "missed": missed,
        "ms_per_frame": 1000 * (time.perf_counter() - t0) / len(frames),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", help="a scene folder with ground-truth poses")
    ap.add_argument("--size", default="320x240", help="WxH the frames are resized to")
    ap.add_argument("--max-frames", type=int, default=300, help="frames from the first (0: all)")
    ap.add_argument(
        "--anchor-every", type=int, nargs="+", default=[1, 5], help="values of tracking.odometry_anchor_every to run"
    )
    ap.add_argument("--method", default="point_to_plane", help="point_to_plane | hybrid | intensity")
    args = ap.parse_args(argv)
    try:
        with open_scene(args.scene, ReaderConfig(size=args.size, max_frames=args.max_frames, prefetch=0)) as scene:
            frames, intr = list(scene), scene.intrinsics
        if any(f.pose_gt is None for f in frames):
            raise UserError(f"{args.scene}: every frame needs a ground-truth pose")
        if len(frames) < 3:
            raise UserError(f"{args.scene}: at least 3 frames are needed, found {len(frames)}")
        rows = [chain(frames, intr, k, args.method) for k in args.anchor_every]
    except (UserError, ValueError) as e:
        print(f"bench_odometry: {e}", file=sys.stderr)
        return 2
    print(f"{len(frames)} frames at {intr.width}x{intr.height}, {args.method}")
    for r in rows:
        print(
            f"anchor every {r['anchor_every']}: ATE {r['ate_cm']:.3f} cm, worst step {r['worst_step_cm']:.3f} cm "
            f"(frame {r['worst_at']}), median step {r['median_step_cm']:.4f} cm, {r['refused']} refused, "
            f"{r['missed']} missed, {r['ms_per_frame']:.0f} ms/frame"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
