"""Find the frames where a scene's ground-truth poses disagree with its own depth images.

For each pair of consecutive frames, the later frame's depth points are moved into the earlier
frame by the ground truth's relative pose and by point-to-plane ICP between the two depth
images; the share of points that land within --radius of the other cloud (the fit) is printed
for both. A pair whose ground-truth fit falls far below ICP's is a step the depth does not
support: a glitch in the ground truth, which inflates a tracker's step error and ATE there
(docs/PERFORMANCE.md has one on 7-Scenes redkitchen). Needs open3d.

    .venv/bin/python tools/check_gt_poses.py ../shared/data/7scenes-redkitchen --max-frames 400
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from panotaichi.config import ReaderConfig  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402


@dataclass(frozen=True)
class StepCheck:
    frame: int  # the later frame's own number
    gt_step_cm: float  # the ground truth's translation between the two frames
    icp_step_cm: float  # ICP's
    gt_fit: float  # share of the later frame's points within the radius under the ground truth's pose
    icp_fit: float  # the same under ICP's


def _cloud(frame, voxel: float):
    import open3d as o3d

    k = frame.intrinsics
    intr = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    depth = o3d.geometry.Image(np.ascontiguousarray(frame.depth, dtype=np.float32))
    cloud = o3d.geometry.PointCloud.create_from_depth_image(depth, intr, depth_scale=1.0, depth_trunc=10.0)
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=30))
    return cloud


def check_steps(frames, radius: float = 0.01, voxel: float = 0.01) -> list[StepCheck]:
    """One StepCheck per consecutive pair of `frames` (Frames with depth and pose_gt)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    out, prev, prev_cloud = [], None, None
    for frame in frames:
        cloud = _cloud(frame, voxel)
        if prev is not None and prev.pose_gt is not None and frame.pose_gt is not None:
            rel_gt = np.linalg.inv(prev.pose_gt) @ frame.pose_gt  # later camera -> earlier camera
            plane = reg.TransformationEstimationPointToPlane()
            icp = reg.registration_icp(cloud, prev_cloud, 3 * radius, np.eye(4), plane)
            fit_gt = reg.evaluate_registration(cloud, prev_cloud, radius, rel_gt).fitness
            fit_icp = reg.evaluate_registration(cloud, prev_cloud, radius, icp.transformation).fitness
            cm = 100.0 * np.linalg.norm(rel_gt[:3, 3]), 100.0 * np.linalg.norm(icp.transformation[:3, 3])
            out.append(StepCheck(frame.frame_id, float(cm[0]), float(cm[1]), float(fit_gt), float(fit_icp)))
        prev, prev_cloud = frame, cloud
    return out


def suspect(checks: list[StepCheck], ratio: float) -> list[StepCheck]:
    """The pairs whose ground-truth fit is below `ratio` times ICP's."""
    return [c for c in checks if c.gt_fit < ratio * c.icp_fit]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", help="scene folder with depth and ground-truth poses")
    ap.add_argument("--start", type=int, default=0, help="first frame to read (default: 0)")
    ap.add_argument("--max-frames", type=int, default=0, help="frames to read from --start; 0 = all")
    ap.add_argument(
        "--radius", type=float, default=0.01, help="metres within which a point counts as fitting (also the voxel size)"
    )
    ap.add_argument("--ratio", type=float, default=0.7, help="flag a pair whose ground-truth fit is below this x ICP's")
    ap.add_argument("--all", action="store_true", help="print every pair, not only the flagged ones")
    args = ap.parse_args(argv)
    try:
        import open3d  # noqa: F401
    except ImportError:
        print("check_gt_poses: needs open3d (pip install open3d)", file=sys.stderr)
        return 2
    cfg = replace(ReaderConfig(), start=args.start, max_frames=args.max_frames)
    try:
        with open_scene(args.scene, cfg, pseudo_labels=False) as scene:
            if not scene.has_poses:
                print(f"check_gt_poses: {args.scene} has no ground-truth poses", file=sys.stderr)
                return 2
            frames = tqdm(scene, total=len(scene), desc="check", unit="frame", file=sys.stderr, leave=False)
            checks = check_steps(frames, radius=args.radius, voxel=args.radius)
    except UserError as e:
        print(f"check_gt_poses: {e}", file=sys.stderr)
        return 2
    flagged = suspect(checks, args.ratio)
    print("frame  gt step cm  icp step cm  gt fit  icp fit")
    for c in checks if args.all else flagged:
        print(f"{c.frame:5d}  {c.gt_step_cm:10.2f}  {c.icp_step_cm:11.2f}  {c.gt_fit:6.3f}  {c.icp_fit:7.3f}")
    fits = np.array([c.gt_fit for c in checks]) if checks else np.zeros(1)
    print(
        f"{len(flagged)} of {len(checks)} steps flagged (ground-truth fit < {args.ratio} x ICP's); "
        f"median ground-truth fit {np.median(fits):.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
