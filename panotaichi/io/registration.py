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


# 7-Scenes' Kinect v1 colour camera, estimated from redkitchen frames 0-399 with their poses by
# `tools/calibrate_color.py ../shared/data/7scenes-redkitchen`: the mean colour difference of
# 160k points seen by two frames 15 apart fell from 0.0555 (colour taken as registered) to 0.0376.
# The focal length is the Kinect v1 colour camera's 525 px. The principal point and the offset are
# not well separated by this data (a shift of one nearly equals a shift of the other at room
# depths); together they put the colour camera about 3 cm to the side, as on the device.
SEVEN_SCENES_COLOR = ColorCamera(fx=525.8, fy=525.8, cx=321.2, cy=234.4, offset=(-0.031, 0.013, 0.0))


def register_color(color: np.ndarray, depth: np.ndarray, K: Intrinsics, cam: ColorCamera) -> np.ndarray:
    """Colour resampled into the depth camera's pixels.

    color (H,W,3) uint8, as the colour camera saw it; depth (H,W) float32 metres, 0 = invalid;
    K: the depth camera at (W,H). Returns (H,W,3) uint8. Where depth is missing, the frame's
    median depth stands in: those pixels take no part in depth losses, and a nominal depth puts
    their colour closer than none would.
    """
    H, W = depth.shape
    valid = depth > 0
    z = np.where(valid, depth, np.median(depth[valid]) if valid.any() else 1.0).astype(np.float64)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    ox, oy, oz = cam.offset
    x = (u - K.cx) / K.fx * z + ox
    y = (v - K.cy) / K.fy * z + oy
    zc = z + oz
    map_x = (x / zc * cam.fx + cam.cx).astype(np.float32)
    map_y = (y / zc * cam.fy + cam.cy).astype(np.float32)
    return cv2.remap(color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
