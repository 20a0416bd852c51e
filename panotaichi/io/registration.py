"""Resampling a colour image into the depth camera, for sensors whose colour and depth are not registered.

A Kinect v1 (7-Scenes) films colour and depth with two cameras: the colour camera has another
focal length and sits a few centimetres beside the depth camera, so a colour pixel and the depth
pixel with the same coordinates see different points, by a parallax that changes with depth.
`register_color` looks up, for each depth pixel, the colour where the colour camera sees that
pixel's 3D point. The map, the poses and the evaluation then all live in the depth camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from panotaichi.io.images import resize_nearest
from panotaichi.types import Intrinsics


@dataclass(frozen=True)
class ColorCamera:
    """Colour camera intrinsics at the depth image's size, and its offset from the depth camera.

    A point X in the depth camera's frame (metres, OpenCV axes) is X + offset in the colour
    camera's frame: no rotation, since the two lenses of a Kinect sit parallel on one board.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    offset: tuple[float, float, float]

    def scaled(self, sx: float, sy: float) -> "ColorCamera":
        """The same camera for its image resampled by (sx, sy), pixel centres as in Intrinsics.resized."""
        return ColorCamera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.offset
        )


# 7-Scenes' Kinect v1 colour camera, estimated from redkitchen frames 0-399 with their poses by
# `tools/calibrate_color.py ../shared/data/7scenes-redkitchen`: the mean colour difference of
# 160k points seen by two frames 15 apart fell from 0.0555 (colour taken as registered) to 0.0376.
# The focal length is the Kinect v1 colour camera's 525 px. The principal point and the offset are
# not well separated by this data (a shift of one nearly equals a shift of the other at room
# depths); together they put the colour camera about 3 cm to the side, as on the device.
SEVEN_SCENES_COLOR = ColorCamera(fx=525.8, fy=525.8, cx=321.2, cy=234.4, offset=(-0.031, 0.013, 0.0))


def _to_color(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: Intrinsics, cam: ColorCamera):
    """Depth pixels (u, v) at depth z (arrays of one shape) -> the colour camera's (column, row, depth)."""
    ox, oy, oz = cam.offset
    x = (u - K.cx) / K.fx * z + ox
    y = (v - K.cy) / K.fy * z + oy
    zc = z + oz
    return x / zc * cam.fx + cam.cx, y / zc * cam.fy + cam.cy, zc


def _color_coords(depth: np.ndarray, K: Intrinsics, cam: ColorCamera) -> tuple[np.ndarray, np.ndarray]:
    """Where the colour camera sees each depth pixel's point: (H,W) float32 column and row maps.
    Where depth is missing, the frame's median depth stands in."""
    H, W = depth.shape
    valid = depth > 0
    z = np.where(valid, depth, np.median(depth[valid]) if valid.any() else 1.0).astype(np.float64)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    cu, cv_, _ = _to_color(u, v, z, K, cam)
    return cu.astype(np.float32), cv_.astype(np.float32)


def register_color(color: np.ndarray, depth: np.ndarray, K: Intrinsics, cam: ColorCamera) -> np.ndarray:
    """Colour resampled into the depth camera's pixels.

    color (h,w,3) uint8, as the colour camera saw it (cam in its pixels); depth (H,W) float32
    metres, 0 = invalid; K: the depth camera at (W,H). Returns (H,W,3) uint8. Missing depth takes
    the median: those pixels take no part in depth losses, and a nominal depth puts their colour
    closer than none would.
    """
    map_x, map_y = _color_coords(depth, K, cam)
    return cv2.remap(color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def register_ids(ids: np.ndarray, depth: np.ndarray, K: Intrinsics, cam: ColorCamera) -> np.ndarray:
    """Label ids (h,w) in the colour camera's pixels -> (H,W) in the depth camera's, nearest neighbour
    (no id is invented between two segments); arguments as in register_color."""
    map_x, map_y = _color_coords(depth, K, cam)
    h, w = ids.shape
    cols = np.clip(np.rint(map_x), 0, w - 1).astype(np.intp)
    rows = np.clip(np.rint(map_y), 0, h - 1).astype(np.intp)
    return ids[rows, cols]


def depth_in_color_camera(depth: np.ndarray, K: Intrinsics, cam: ColorCamera, size: tuple[int, int]) -> np.ndarray:
    """The depth the colour camera would see: depth (H,W) metres in the camera of K, splatted into the
    colour camera (cam, for an image of `size` = (w,h)) with the nearest surface kept; (h,w) float32,
    0 where no depth pixel lands."""
    H, W = depth.shape
    w, h = size
    # Splat at the depth image's own resolution, so a point covers one pixel, then resample.
    low = cam.scaled(W / w, H / h)
    valid = depth > 0
    v, u = np.nonzero(valid)
    cu, cv_, zc = _to_color(u.astype(np.float64), v.astype(np.float64), depth[valid].astype(np.float64), K, low)
    cu, cv_ = np.rint(cu).astype(np.intp), np.rint(cv_).astype(np.intp)
    inside = (zc > 0) & (cu >= 0) & (cu < W) & (cv_ >= 0) & (cv_ < H)
    out = np.full(H * W, np.inf)
    np.minimum.at(out, cv_[inside] * W + cu[inside], zc[inside])
    out = np.where(np.isfinite(out), out, 0.0).reshape(H, W).astype(np.float32)
    # Parallax opens one-pixel cracks behind edges: fill them from the nearest surface around.
    holes = out == 0
    far = np.float32(np.finfo(np.float32).max)  # what erode also pads the border with
    grown = cv2.erode(np.where(holes, far, out), np.ones((3, 3), np.uint8))
    out = np.where(holes & (grown < far), grown, out)
    return cv2.resize(out, (w, h), interpolation=cv2.INTER_NEAREST) if (w, h) != (W, H) else out


@dataclass(frozen=True)
class StoredColor:
    """How the scene's stored colour images, and the label files that share their pixels, sit
    against its frames. camera None: a frame's colour is the stored image resized; else the stored
    image comes from `camera` (at the depth image's native size `native` = (W,H)) and is registered."""

    camera: ColorCamera | None
    native: tuple[int, int]

    def _camera_for(self, size: tuple[int, int]) -> ColorCamera:
        return self.camera.scaled(size[0] / self.native[0], size[1] / self.native[1])

    def ids_to_frame(self, ids: np.ndarray, depth: np.ndarray, K: Intrinsics) -> np.ndarray:
        """ids (h,w) in stored pixels -> (H,W) in the pixels of a frame (depth (H,W), camera K)."""
        if self.camera is None:
            return resize_nearest(ids, K.width, K.height)
        return register_ids(ids, depth, K, self._camera_for((ids.shape[1], ids.shape[0])))

    def depth_to_stored(self, depth: np.ndarray, K: Intrinsics, size: tuple[int, int]) -> tuple[np.ndarray, Intrinsics]:
        """A frame's depth (H,W) seen from the stored image's pixels, size (w,h); and that camera."""
        w, h = size
        if self.camera is None:
            return resize_nearest(depth, w, h), K.resized(w, h)
        cam = self._camera_for(size)
        return depth_in_color_camera(depth, K, cam, size), Intrinsics(cam.fx, cam.fy, cam.cx, cam.cy, w, h)
