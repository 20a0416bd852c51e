"""Readers on the real scenes of shared/data: intrinsics, depth units, pose conventions."""

import numpy as np
import pytest

from panotaichi.config import ReaderConfig
from panotaichi.geometry import invert_pose
from panotaichi.io import detect_layout, open_scene
from tests.conftest import require_shared
from tests.helpers.scene_files import reprojection_error


def test_7scenes_redkitchen():
    root = require_shared("7scenes-redkitchen")
    assert detect_layout(root) == "7scenes"
    scene = open_scene(root, ReaderConfig())
    assert len(scene) == 400 and scene.layout == "7scenes" and scene.has_poses
    K = scene.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (585, 585, 320, 240, 640, 480)
    f0, f10 = scene.frame(0), scene.frame(10)
    assert f0.color.dtype == np.uint8 and f0.color.shape == (480, 640, 3)
    assert f0.depth.dtype == np.float32 and f0.depth.shape == (480, 640)
    valid = f0.depth[f0.depth > 0]
    assert 0.5 < np.median(valid) < 4.0 and valid.max() < 10.0  # metres, not millimetres
    assert f10.frame_id == 10 and f10.timestamp == 10.0 and f10.name == "frame-000010"
    # Depth-to-depth, since colour and depth are not perfectly registered on 7-Scenes.
    assert reprojection_error(f0, f10) < 0.02
    if (root / "panoptic_pred").is_dir():
        assert scene.has_pseudo_labels and not scene.has_gt_labels and scene.categories
        assert f0.pseudo_labels.ids.shape == (480, 640)


def colour_disagreement(fa, fb) -> float:
    """Mean colour difference (0-1) of frame a's depth points and where the GT poses put them in b."""
    K = fa.intrinsics
    v, u = np.nonzero(fa.depth > 0)
    z = fa.depth[v, u].astype(np.float64)
    cam_a = np.linalg.inv(K.K) @ np.stack([u * z, v * z, z])
    T = invert_pose(fb.pose_gt) @ fa.pose_gt
    cam_b = T[:3, :3] @ cam_a + T[:3, 3:]
    ub = np.round(cam_b[0] / cam_b[2] * K.fx + K.cx).astype(int)
    vb = np.round(cam_b[1] / cam_b[2] * K.fy + K.cy).astype(int)
    ok = (cam_b[2] > 0.1) & (ub >= 0) & (ub < K.width) & (vb >= 0) & (vb < K.height)
    ok[ok] = np.abs(fb.depth[vb[ok], ub[ok]] - cam_b[2, ok]) < 0.05  # not occluded in b
    diff = fa.color[v[ok], u[ok]].astype(np.float64) - fb.color[vb[ok], ub[ok]]
    return float(np.abs(diff).mean() / 255)


def test_7scenes_registered_colour_agrees_across_views():
    root = require_shared("7scenes-redkitchen")
    stored = open_scene(root, ReaderConfig(register_color=False))
    registered = open_scene(root, ReaderConfig())
    for a, b in ((0, 15), (200, 215)):
        before = colour_disagreement(stored.frame(a), stored.frame(b))
        after = colour_disagreement(registered.frame(a), registered.frame(b))
        assert after < 0.85 * before, (a, b, before, after)


def test_replica_office0_sample():
    root = require_shared("replica-office0-sample", "office0")
    scene = open_scene(root, ReaderConfig())
    assert scene.layout == "replica" and len(scene) == 4 and scene.has_poses
    K = scene.intrinsics  # from the parent's cam_params.json
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (600, 600, 599.5, 339.5, 1200, 680)
    fixed = open_scene(root, ReaderConfig(replica_center_fix=True)).intrinsics
    assert (fixed.cx, fixed.cy) == (599.0, 339.0)
    first, last = scene.frame(0), scene.frame(len(scene) - 1)
    assert 0.3 < np.median(first.depth[first.depth > 0]) < 6.0
    assert reprojection_error(first, last) < 0.02


def test_resize_real_frame_keeps_geometry():
    root = require_shared("replica-office0-sample", "office0")
    scene = open_scene(root, ReaderConfig(size="300x170"))
    assert scene.intrinsics.width == 300 and scene.intrinsics.fx == pytest.approx(150.0)
    first, last = scene.frame(0), scene.frame(3)
    assert first.color.shape == (170, 300, 3) and first.depth.shape == (170, 300)
    assert reprojection_error(first, last) < 0.02


def _tum_list(path):
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def test_tum_fr1_xyz():
    """TUM's own conventions: 5000 depth units per metre, colour and depth associated by time,
    the motion-capture pose nearest in time, the Freiburg 1 camera from the folder name."""
    root = require_shared("tum-fr1-xyz-0037")
    assert detect_layout(root) == "tum"
    scene = open_scene(root, ReaderConfig())
    assert len(scene) == 37 and scene.has_poses
    K = scene.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    rgb, gt = _tum_list(root / "rgb.txt"), _tum_list(root / "groundtruth.txt")
    f0, f20 = scene.frame(0), scene.frame(20)
    assert f0.name == rgb[0][1].split("/")[-1].removesuffix(".png") and abs(f0.timestamp - float(rgb[0][0])) < 1e-6
    valid = f0.depth[f0.depth > 0]
    assert 0.5 < np.median(valid) < 3.0 and valid.max() < 8.0  # metres at 5000 units per metre
    t_gt = np.array([float(r[0]) for r in gt])
    nearest = gt[int(np.argmin(np.abs(t_gt - f0.timestamp)))]
    assert np.allclose(f0.pose_gt[:3, 3], [float(v) for v in nearest[1:4]])
    # The motion-capture poses carry the depth of one frame onto another 25 cm away (0.8% off;
    # 9% with the poses inverted).
    assert reprojection_error(f0, f20) < 0.03


@pytest.mark.parametrize("frames", [10, pytest.param(37, marks=pytest.mark.slow)])
def test_tum_fr1_xyz_short_run(tmp_path, frames):
    """`stream` on the real TUM frames, geometry only, at 160x120 on the CPU budget for real data
    (37 frames: ATE 0.85 cm on the 2-core machine)."""
    from panotaichi.cli import main
    from panotaichi.eval.trajectory import ate_rmse
    from panotaichi.geometry import read_tum_trajectory
    from tests.conftest import ROOT

    root = require_shared("tum-fr1-xyz-0037")
    run_dir = tmp_path / "r"
    assert (
        main(
            [
                "stream",
                str(root),
                "--out",
                str(run_dir),
                "--max-frames",
                str(frames),
                "--size",
                "160x120",
                "--no-panoptic",
                "--no-progress",
                "--arch",
                "cpu",
                "--config",
                str(ROOT / "configs" / "cpu-fast-real.toml"),
            ]
        )
        == 0
    )
    stamps, poses = read_tum_trajectory(run_dir / "trajectory.txt")
    scene = open_scene(root, ReaderConfig())
    assert np.allclose(stamps, [e.timestamp for e in scene.entries[:frames]])
    gt = np.array([scene.frame(i).pose_gt[:3, 3] for i in range(frames)])
    ate = ate_rmse(poses[:, :3, 3], gt)
    print(f"TUM fr1/xyz, {frames} frames at 160x120: ATE {ate * 100:.2f} cm")
    assert ate < 0.03
