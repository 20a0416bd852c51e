"""RGB-D odometry (Open3D's tensor multi-scale ICP): tracking's starting guess.

Measured against the true steps (docs/PERFORMANCE.md, "Tracking's starting guess"): point-to-plane
ICP lands far closer than constant velocity on the synthetic scenes and as close on 7-Scenes, in
30-40 ms at 320x240 on two cores. Colour (the "hybrid" method) was worse on both. ICP always
starts from the identity: started from constant velocity's guess it stopped short of the
optimum, and over a sequence the guesses and the poses made from them ran away together.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from panotaichi.geometry import invert_pose
from panotaichi.slam.pose import rotation_angle_deg
from panotaichi.types import Frame, Intrinsics

_METHODS = {
    "point_to_plane": o3d.t.pipelines.odometry.Method.PointToPlane,
    "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
    "intensity": o3d.t.pipelines.odometry.Method.Intensity,
}
ITERATIONS = (10, 5, 3)  # per pyramid level, coarsest first
MIN_FITNESS = 0.3  # share of the pixels ICP matched, below which the step is not trusted
DEPTH_MAX = 10.0  # metres; the readers already drop invalid depth
# a registration to the reference further than this from the expected pose is taken for a failure
AGREE_M, AGREE_DEG = 0.003, 0.5


class FrameOdometry:
    """The camera's pose from ICP between its RGB-D and that of a reference frame tracked before.

    The reference is renewed every `anchor_every`-th frame; in between each frame is registered
    to it directly, so those frames' ICP errors do not add up along a frame-to-frame chain (over
    300 synthetic frames ICP alone drifts 0.69 cm with anchor_every 1 and 0.23 cm with 5,
    docs/PERFORMANCE.md). A registration to the reference is taken where it agrees with the
    caller's expectation (constant velocity's guess) to AGREE_M and AGREE_DEG; else, or where
    it fails, the previous frame's is, as with anchor_every = 1.

    `predict(frame, expected)` returns the frame's c2w (4,4) float64, or None for the first
    frame, a frame without enough matched depth, or an ICP that did not converge;
    `settle(pose)` hands it the frame's tracked c2w afterwards."""

    def __init__(self, intr: Intrinsics, method: str = "point_to_plane", anchor_every: int = 1):
        if method not in _METHODS:
            raise ValueError(f"odometry method {method!r}: expected one of {', '.join(_METHODS)}")
        if anchor_every < 1:
            raise ValueError(f"odometry anchor_every must be at least 1, not {anchor_every}")
        self.method = _METHODS[method]
        self.anchor_every = anchor_every
        self.K = o3c.Tensor(np.asarray(intr.K, dtype=np.float64))
        self.criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(i) for i in ITERATIONS]
        self._prev: tuple[o3d.t.geometry.RGBDImage, np.ndarray] | None = None  # (RGB-D, c2w)
        self._ref: tuple[o3d.t.geometry.RGBDImage, np.ndarray] | None = None
        self._cur: o3d.t.geometry.RGBDImage | None = None
        self._since = 0  # frames settled since the reference
        self.refused = 0  # registrations to the reference that disagreed or failed

    def reset(self) -> None:
        """Forget the frames tracked before (after a resume, or a gap in the stream)."""
        self._prev, self._ref, self._cur, self._since = None, None, None, 0

    def predict(self, frame: Frame, expected: np.ndarray | None = None) -> np.ndarray | None:
        """The frame's c2w (4,4) or None; expected (4,4): the pose a registration to the reference
        must agree with (None: any)."""
        self._cur = _rgbd(frame)
        if self._ref is not None and self._ref is not self._prev:
            c2w = self._register(self._ref)
            if c2w is not None and (expected is None or agrees(c2w, expected)):
                return c2w
            self.refused += 1
        return self._register(self._prev) if self._prev is not None else None

    def settle(self, pose: np.ndarray) -> None:
        """The frame last predicted was tracked at c2w `pose` (4,4)."""
        self._prev = (self._cur, np.asarray(pose, np.float64).copy())
        self._since += 1
        if self._ref is None or self._since >= self.anchor_every:
            self._ref, self._since = self._prev, 0

    def _register(self, target: tuple) -> np.ndarray | None:
        """The current frame's c2w by ICP against target (RGB-D, c2w), or None."""
        rgbd, pose = target
        try:  # source = current, target: the result maps current-camera points to the target camera
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                self._cur, rgbd, self.K, o3c.Tensor(np.eye(4)), 1.0, DEPTH_MAX, self.criteria, self.method
            )
        except RuntimeError:  # too few correspondences at some level
            return None
        T = result.transformation.numpy().astype(np.float64)
        if result.fitness < MIN_FITNESS or not np.isfinite(T).all():
            return None
        return pose @ T


def agrees(a: np.ndarray, b: np.ndarray) -> bool:
    """Two c2w poses (4,4) within AGREE_M of each other and AGREE_DEG of rotation."""
    d = invert_pose(a) @ b
    return bool(np.linalg.norm(d[:3, 3]) <= AGREE_M and rotation_angle_deg(d[:3, :3]) <= AGREE_DEG)


def _rgbd(frame: Frame) -> o3d.t.geometry.RGBDImage:
    color = np.ascontiguousarray(frame.color, dtype=np.float32) / 255.0  # intensity needs [0, 1]
    depth = np.ascontiguousarray(frame.depth, dtype=np.float32)
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(color)), o3d.t.geometry.Image(o3c.Tensor(depth)))
