"""Pinhole ray casting with Open3D's RaycastingScene in this project's pixel convention.

Pixel (col, row) has its centre at (col, row) (FORMATS.md), so the ray of a pixel is
K^-1 [col, row, 1] (Open3D's `create_rays_pinhole` would sample at +0.5). With the camera-frame
direction's z equal to 1, the hit distance RaycastingScene returns (in units of the direction's
length) is the z-depth along the optical axis, which is what depth images store.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from panotaichi.types import Intrinsics


def camera_directions(intr: Intrinsics) -> np.ndarray:
    """(H,W,3) float64 camera-frame ray directions with z = 1."""
    cols, rows = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    return np.stack([(cols - intr.cx) / intr.fx, (rows - intr.cy) / intr.fy, np.ones_like(cols)], axis=-1)


@dataclass
class Hits:
    """What one camera sees; void pixels (no hit) have depth 0 and geometry -1.

    depth (H,W) float32 z-depth in metres; geometry (H,W) int64 geometry id; triangle (H,W) int64
    triangle index within that geometry; bary (H,W,2) float32 barycentric (u, v) of the hit, so
    that the hit point is (1-u-v) p0 + u p1 + v p2; normal (H,W,3) float32 world-frame triangle
    normal; origin (3,) camera centre; dirs (H,W,3) float32 world-frame ray directions with
    camera-frame z = 1.
    """

    depth: np.ndarray
    geometry: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    origin: np.ndarray
    dirs: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.geometry >= 0

    @property
    def points(self) -> np.ndarray:
        """(H,W,3) float32 world-frame hit points (the camera centre where nothing is hit)."""
        return (self.origin + self.dirs * self.depth[..., None]).astype(np.float32)

    @property
    def view(self) -> np.ndarray:
        """(H,W,3) float32 unit world-frame ray directions."""
        return (self.dirs / np.sqrt(np.einsum("hwc,hwc->hw", self.dirs, self.dirs))[..., None]).astype(np.float32)


class Raycaster:
    """Casts the rays of one pinhole camera into a RaycastingScene at any camera-to-world pose."""

    def __init__(self, scene: o3d.t.geometry.RaycastingScene, intr: Intrinsics):
        self.scene = scene
        self.intr = intr
        self._dirs = camera_directions(intr).reshape(-1, 3)  # (H*W,3)

    def cast(self, c2w: np.ndarray) -> Hits:
        """c2w (4,4) camera-to-world, OpenCV axes."""
        H, W = self.intr.height, self.intr.width
        R, t = c2w[:3, :3], c2w[:3, 3]
        rays = np.empty((H * W, 6), dtype=np.float32)
        rays[:, :3] = t
        # world directions, length 1 / cos(angle to the axis); einsum, as BLAS threads contend on busy CPUs
        rays[:, 3:] = np.einsum("nc,rc->nr", self._dirs, R)
        out = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = out["t_hit"].numpy()
        valid = np.isfinite(t_hit)
        depth = np.where(valid, t_hit, 0.0).astype(np.float32)
        geom = out["geometry_ids"].numpy().astype(np.int64)
        geom[~valid] = -1
        tri = out["primitive_ids"].numpy().astype(np.int64)
        tri[~valid] = -1
        return Hits(
            depth=depth.reshape(H, W),
            geometry=geom.reshape(H, W),
            triangle=tri.reshape(H, W),
            bary=out["primitive_uvs"].numpy().reshape(H, W, 2),
            normal=out["primitive_normals"].numpy().reshape(H, W, 3),
            origin=rays[0, :3].copy(),
            dirs=rays[:, 3:].reshape(H, W, 3),
        )
