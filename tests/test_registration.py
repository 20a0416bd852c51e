"""Colour-to-depth registration (io/registration.py) on a textured plane with a known colour camera."""

import numpy as np

from panotaichi.io.registration import ColorCamera, register_color
from panotaichi.types import Intrinsics

W, H, Z = 160, 120, 1.5
K = Intrinsics(150.0, 150.0, 79.5, 59.5, W, H)
CAM = ColorCamera(fx=130.0, fy=131.0, cx=82.0, cy=57.0, offset=(-0.03, 0.01, 0.005))


def texture(x, y):
    """A smooth RGB pattern on the plane z = Z, in the depth camera's metres."""
    return np.stack([0.5 + 0.4 * np.sin(9 * x), 0.5 + 0.4 * np.cos(7 * y), 0.5 + 0.3 * np.sin(5 * (x + y))], -1)


def pixels():
    return np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))


def test_register_color_puts_colour_on_the_depth_pixels():
    u, v = pixels()
    # What the depth camera would see: the plane's texture at each depth pixel's ray.
    want = texture((u - K.cx) / K.fx * Z, (v - K.cy) / K.fy * Z)
    # What the colour camera sees: its rays hit the plane at colour-frame depth Z + offset z.
    ox, oy, oz = CAM.offset
    zc = Z + oz
    seen = texture((u - CAM.cx) / CAM.fx * zc - ox, (v - CAM.cy) / CAM.fy * zc - oy)
    color = np.round(seen * 255).astype(np.uint8)
    depth = np.full((H, W), Z, np.float32)
    depth[:10, :20] = 0.0  # missing depth: the median (Z) stands in, so these stay right too
    got = register_color(color, depth, K, CAM).astype(np.float64) / 255
    assert got.shape == (H, W, 3) and got.dtype == np.float64
    inner = np.s_[8:-8, 8:-8]  # the colour camera's view covers these; the border replicates
    assert np.abs(got[inner] - want[inner]).max() < 0.02
    as_stored = color.astype(np.float64) / 255
    assert np.abs(as_stored[inner] - want[inner]).mean() > 10 * np.abs(got[inner] - want[inner]).mean()


def test_register_color_with_the_depth_camera_is_the_identity():
    rng = np.random.default_rng(0)
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
    same = ColorCamera(K.fx, K.fy, K.cx, K.cy, (0.0, 0.0, 0.0))
    assert np.array_equal(register_color(color, depth, K, same), color)
