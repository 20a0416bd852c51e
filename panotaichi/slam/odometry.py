"""Frame-to-frame RGB-D odometry (Open3D's tensor multi-scale ICP): tracking's starting guess.

Measured against the true steps (docs/PERFORMANCE.md, "Tracking's starting guess"): point-to-plane
ICP lands far closer than constant velocity on the synthetic scenes and as close on 7-Scenes, in
30-40 ms at 320x240 on two cores. Colour (the "hybrid" method) was worse on both.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from panotaichi.types import Frame, Intrinsics

_METHODS = {
    "point_to_plane": o3d.t.pipelines.odometry.Method.PointToPlane,
    "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
    "intensity": o3d.t.pipelines.odometry.Method.Intensity,
}
ITERATIONS = (10, 5, 3)  # per pyramid level, coarsest first
MIN_FITNESS = 0.3  # share of the pixels ICP matched, below which the step is not trusted
DEPTH_MAX = 10.0  # metres; the readers already drop invalid depth


class FrameOdometry:
    """The camera's motion from the previous frame to the current one, as ICP between their RGB-D.

    `step(frame)` returns the relative pose prev_c2w^-1 @ cur_c2w (4,4) float64, or None for the
    first frame, a frame without enough matched depth, or an ICP that did not converge."""

    def __init__(self, intr: Intrinsics, method: str = "point_to_plane"):
        if method not in _METHODS:
            raise ValueError(f"odometry method {method!r}: expected one of {', '.join(_METHODS)}")
        self.method = _METHODS[method]
        self.K = o3c.Tensor(np.asarray(intr.K, dtype=np.float64))
        self.criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(i) for i in ITERATIONS]
        self._prev: o3d.t.geometry.RGBDImage | None = None

    def reset(self) -> None:
        """Forget the previous frame (after a resume, or a gap in the stream)."""
        self._prev = None

    def step(self, frame: Frame) -> np.ndarray | None:
        cur = _rgbd(frame)
        prev, self._prev = self._prev, cur
        if prev is None:
            return None
        try:  # source = current, target = previous: the result maps current-camera points to the previous camera
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                cur, prev, self.K, o3c.Tensor(np.eye(4)), 1.0, DEPTH_MAX, self.criteria, self.method
            )
        except RuntimeError:  # too few correspondences at some level
            return None
        T = result.transformation.numpy().astype(np.float64)
        if result.fitness < MIN_FITNESS or not np.isfinite(T).all():
            return None
        return T


def _rgbd(frame: Frame) -> o3d.t.geometry.RGBDImage:
    color = np.ascontiguousarray(frame.color, dtype=np.float32) / 255.0  # intensity needs [0, 1]
    depth = np.ascontiguousarray(frame.depth, dtype=np.float32)
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(color)), o3d.t.geometry.Image(o3c.Tensor(depth)))
