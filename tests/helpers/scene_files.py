"""Tiny synthetic scenes written in every file layout, for the reader tests: a tilted plane whose
depth is known in closed form for any camera pose, and the check that moves one frame's depth
points into another."""

from __future__ import annotations

import json

import cv2
import numpy as np

from panotaichi.geometry import invert_pose, make_pose, rotmat_to_quat
from panotaichi.io.labels import PanopticWriter
from panotaichi.types import Category, Intrinsics, Segment


W, H = 32, 24
K = Intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2, W, H)
PLANE_N = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
PLANE_D = 2.0  # points X with n.X = d
CATS = {1: Category(1, "wall", False, (200, 200, 200)), 5: Category(5, "chair", True, (255, 0, 0))}


def _rot(ax: float, ay: float) -> np.ndarray:
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def plane_depth(K: Intrinsics, T: np.ndarray) -> np.ndarray:
    """(H,W) depth of the plane seen by a camera with camera-to-world pose T (4,4)."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], -1)  # z = 1
    c = T[:3, 3]
    s = (PLANE_D - PLANE_N @ c) / (rays @ (T[:3, :3].T @ PLANE_N))  # ray length in units of z
    return s.astype(np.float32)


def make_frames(n: int, K: Intrinsics = K):
    """n (colour (H,W,3) uint8, depth (H,W) float32 m, pose c2w (4,4)) along a small arc."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        T = make_pose(_rot(0.02 * i, -0.03 * i), np.array([0.03 * i, -0.01 * i, 0.02 * i]))
        color = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
        out.append((color, plane_depth(K, T), T))
    return out


def _png(path, img) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def _bgr(rgb):
    return np.ascontiguousarray(rgb[..., ::-1])


def write_replica(root, frames, cam_params=True):
    for i, (c, d, _) in enumerate(frames):
        _png(root / "results" / f"frame{i:06d}.jpg", _bgr(c))
        _png(root / "results" / f"depth{i:06d}.png", np.round(d * 6553.5).astype(np.uint16))
    (root / "traj.txt").write_text("".join(" ".join(f"{v:.17g}" for v in T.ravel()) + "\n" for _, _, T in frames))
    if cam_params:
        (root / "cam_params.json").write_text(
            json.dumps(
                {
                    "camera": {
                        "w": K.width,
                        "h": K.height,
                        "fx": K.fx,
                        "fy": K.fy,
                        "cx": K.cx,
                        "cy": K.cy,
                        "scale": 6553.5,
                    }
                }
            )
        )
    return root


def write_7scenes(root, frames):
    root.mkdir(parents=True, exist_ok=True)
    for i, (c, d, T) in enumerate(frames):
        _png(root / f"frame-{i:06d}.color.png", _bgr(c))
        _png(root / f"frame-{i:06d}.depth.png", np.round(d * 1000).astype(np.uint16))
        np.savetxt(root / f"frame-{i:06d}.pose.txt", T)
    np.savetxt(root / "camera-intrinsics.txt", K.K)
    return root


def write_tum(root, frames, dt_depth=0.004):
    """Colour at 30 Hz from t=100, depth slightly later, ground truth at 100 Hz (an offset quarter period)."""
    root.mkdir(parents=True, exist_ok=True)
    rgb, dep = ["# colour images"], ["# depth images"]
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for i, (c, d, T) in enumerate(frames):
        t = 100.0 + i / 30
        _png(root / "rgb" / f"{t:.6f}.png", _bgr(c))
        _png(root / "depth" / f"{t + dt_depth:.6f}.png", np.round(d * 5000).astype(np.uint16))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + dt_depth:.6f} depth/{t + dt_depth:.6f}.png")
        q = rotmat_to_quat(T[:3, :3])
        gt.append(f"{t - 0.001:.6f} " + " ".join(f"{v:.12f}" for v in (*T[:3, 3], *q)))
        # A decoy pose 9 ms later: the nearest-in-time rule must not pick it.
        gt.append(f"{t + 0.009:.6f} 5 5 5 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (root / "intrinsics.txt").write_text(f"{K.fx} {K.fy} {K.cx} {K.cy}\n")
    return root


def write_scannet(root, frames, color_scale=2):
    for i, (c, d, T) in enumerate(frames):
        big = cv2.resize(_bgr(c), (W * color_scale, H * color_scale), interpolation=cv2.INTER_NEAREST)
        _png(root / "color" / f"{i}.jpg", big)
        _png(root / "depth" / f"{i}.png", np.round(d * 1000).astype(np.uint16))
        (root / "pose").mkdir(exist_ok=True)
        np.savetxt(root / "pose" / f"{i}.txt", T)
    (root / "intrinsic").mkdir()
    K4 = np.eye(4)
    K4[:3, :3] = K.K
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K4)
    return root


def write_labels(root, names, sub="panoptic_gt", size=(W, H)):
    """Two segments per frame: a wall on the left half, a chair (instance 7) on the right."""
    w = PanopticWriter(root / sub, CATS)
    for name in names:
        ids = np.zeros((size[1], size[0]), np.int32)
        ids[:, : size[0] // 2] = 1
        ids[:, size[0] // 2 :] = 7
        w.write(name, ids, {1: Segment(1, 1), 7: Segment(7, 5)})
    w.close()


# ------------------------------------------------------------------------------------------ layouts


def reprojection_error(fa, fb) -> float:
    """Median relative depth error of frame a's depth points moved into frame b by the GT poses."""
    K = fa.intrinsics.K
    H, W = fb.depth.shape
    v, u = np.nonzero(fa.depth > 0)
    z = fa.depth[v, u].astype(np.float64)
    cam_a = np.linalg.inv(K) @ np.stack([u * z, v * z, z])  # (3,N)
    world = fa.pose_gt[:3, :3] @ cam_a + fa.pose_gt[:3, 3:]
    w2b = invert_pose(fb.pose_gt)
    cam_b = w2b[:3, :3] @ world + w2b[:3, 3:]
    front = cam_b[2] > 0.05
    uvw = K @ cam_b[:, front]
    ub = np.round(uvw[0] / uvw[2]).astype(int)
    vb = np.round(uvw[1] / uvw[2]).astype(int)
    inside = (ub >= 0) & (ub < W) & (vb >= 0) & (vb < H)
    zb = cam_b[2, front][inside]
    measured = fb.depth[vb[inside], ub[inside]]
    ok = measured > 0
    assert ok.sum() > 0.2 * len(z), "too little overlap to test the poses"
    return float(np.median(np.abs(zb[ok] - measured[ok]) / measured[ok]))
