"""Find the frames where a scene's ground-truth poses disagree with its own depth images.

For each pair of consecutive frames, the later frame's depth points are moved into the earlier
frame by the ground truth's relative pose and by point-to-plane ICP between the two depth
images; the share of points that land within --radius of the other cloud (the fit) is printed
for both. A pair whose ground-truth fit falls far below ICP's is a step the depth does not
support: a glitch in the ground truth, which inflates a tracker's step error and ATE there
(docs/PERFORMANCE.md has one on 7-Scenes redkitchen). With --run, the ATE of that run's
trajectory is printed as scored and with the ground truth's own step taken at each flagged pair
(the estimate after it moved rigidly to agree there): the share of the ATE the glitches cost.
Needs open3d.

    .venv/bin/python tools/check_gt_poses.py ../shared/data/7scenes-redkitchen --max-frames 400 [--run RUN]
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
from panotaichi.errors import InputError, UserError  # noqa: E402
from panotaichi.eval.trajectory import associate, trajectory_errors  # noqa: E402
from panotaichi.geometry import read_tum_trajectory  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402


@dataclass(frozen=True)
class StepCheck:
    frame: int  # the later frame's own number
    gt_step_cm: float  # the ground truth's translation between the two frames
    icp_step_cm: float  # ICP's
    gt_fit: float  # share of the later frame's points within the radius under the ground truth's pose
    icp_fit: float  # the same under ICP's
    stamps: tuple[float, float]  # the earlier and the later frame's timestamps
    gt_rel: np.ndarray  # (4,4) the ground truth's relative pose: later camera -> earlier camera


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
            stamps = (prev.timestamp, frame.timestamp)
            row = (float(cm[0]), float(cm[1]), float(fit_gt), float(fit_icp), stamps, rel_gt)
            out.append(StepCheck(frame.frame_id, *row))
        prev, prev_cloud = frame, cloud
    return out


def suspect(checks: list[StepCheck], ratio: float) -> list[StepCheck]:
    """The pairs whose ground-truth fit is below `ratio` times ICP's."""
    return [c for c in checks if c.gt_fit < ratio * c.icp_fit]


def with_reference_steps(stamps, poses, steps) -> np.ndarray:
    """The estimated poses (N,4,4) at `stamps` (time order) with the reference's relative pose
    taken at each of `steps` [(earlier stamp, later stamp, (4,4) later -> earlier camera)]: every
    pose from the later frame on is moved by the one rigid transform that makes the estimate's
    step there equal the reference's. Steps whose frames the run lacks are left out."""
    stamps = np.asarray(stamps, np.float64)
    out = np.array(poses, dtype=np.float64)
    for t0, t1, rel in sorted(steps, key=lambda s: s[1]):
        found, rows = associate(np.array([t0, t1]), stamps)
        if len(found) < 2:
            continue
        a, b = int(rows[0]), int(rows[1])
        move = out[a] @ rel @ np.linalg.inv(out[b])
        out[b:] = move @ out[b:]
    return out


def run_ate(trajectory, gt: list[tuple[float, np.ndarray]], flagged: list[StepCheck]) -> tuple[float, float]:
    """(ATE cm as `eval` scores it, ATE cm with the reference's step at the flagged pairs) of a
    run's trajectory (timestamps (N,), poses (N,4,4)); InputError when no timestamp matches."""
    stamps, poses = trajectory
    ref_stamps = np.array([t for t, _ in gt])
    ref_poses = np.array([p for _, p in gt])
    fixed_poses = with_reference_steps(stamps, poses, [(*c.stamps, c.gt_rel) for c in flagged])
    try:
        scored = trajectory_errors(stamps, poses, ref_stamps, ref_poses)["ate_rmse_cm"]
        fixed = trajectory_errors(stamps, fixed_poses, ref_stamps, ref_poses)["ate_rmse_cm"]
    except ValueError as e:  # no timestamp in common: a run of another scene or slice
        raise InputError(f"the run's trajectory does not match the frames read: {e}") from None
    return scored, fixed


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
    ap.add_argument(
        "--run",
        type=Path,
        default=None,
        help="a stream run folder of this scene: its ATE with and without the flagged steps",
    )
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
            trajectory = read_tum_trajectory(args.run / "trajectory.txt") if args.run is not None else None
            gt: list[tuple[float, np.ndarray]] = []
            frames = tqdm(scene, total=len(scene), desc="check", unit="frame", file=sys.stderr, leave=False)
            checks = check_steps(_noting_poses(frames, gt), radius=args.radius, voxel=args.radius)
            flagged = suspect(checks, args.ratio)
            ates = run_ate(trajectory, gt, flagged) if trajectory is not None else None
    except UserError as e:
        print(f"check_gt_poses: {e}", file=sys.stderr)
        return 2
    print("frame  gt step cm  icp step cm  gt fit  icp fit")
    for c in checks if args.all else flagged:
        print(f"{c.frame:5d}  {c.gt_step_cm:10.2f}  {c.icp_step_cm:11.2f}  {c.gt_fit:6.3f}  {c.icp_fit:7.3f}")
    fits = np.array([c.gt_fit for c in checks]) if checks else np.zeros(1)
    print(
        f"{len(flagged)} of {len(checks)} steps flagged (ground-truth fit < {args.ratio} x ICP's); "
        f"median ground-truth fit {np.median(fits):.3f}"
    )
    if ates is not None:
        print(f"{args.run}: ATE {ates[0]:.3f} cm; {ates[1]:.3f} cm with the ground truth's step at the flagged pairs")
    return 0


def _noting_poses(frames, gt: list):
    """The frames, each one's (timestamp, ground-truth pose) appended to `gt` as it passes."""
    for frame in frames:
        if frame.pose_gt is not None:
            gt.append((frame.timestamp, np.asarray(frame.pose_gt, np.float64)))
        yield frame


if __name__ == "__main__":
    sys.exit(main())
