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


def test_depth_in_color_camera_matches_a_tilted_plane():
    """The depth the colour camera sees of the plane z = Z + a x (depth-camera frame), analytically."""
    from panotaichi.io.registration import depth_in_color_camera

    a = 0.3
    u, v = pixels()
    dx = (u - K.cx) / K.fx
    depth = (Z / (1 - a * dx)).astype(np.float32)  # the depth camera's rays meet the plane there
    for size in ((W, H), (2 * W, 2 * H)):
        cam = CAM.scaled(size[0] / W, size[1] / H)
        got = depth_in_color_camera(depth, K, cam, size)
        assert got.shape == (size[1], size[0])
        cu, cv_ = np.meshgrid(np.arange(size[0], dtype=np.float64), np.arange(size[1], dtype=np.float64))
        ox, oy, oz = CAM.offset
        t = (Z + oz - a * ox) / (1 - a * (cu - cam.cx) / cam.fx)  # colour-frame depth along each ray
        inner = np.s_[size[1] // 10 : -size[1] // 10, size[0] // 10 : -size[0] // 10]
        assert (got[inner] > 0).all() and np.abs(got[inner] - t[inner]).max() < 0.01
        assert got.max() < 2 * Z  # no stand-in value leaks out of the hole filling


def test_register_ids_moves_labels_as_register_color_moves_colour():
    from panotaichi.io.registration import StoredColor, register_ids
    from panotaichi.io.images import resize_nearest

    u, _ = pixels()
    ids = (u // 16).astype(np.int32) + 1  # vertical stripes, 16 px wide, in the colour camera
    color = np.repeat((ids * 20).astype(np.uint8)[..., None], 3, axis=2)
    rng = np.random.default_rng(1)
    depth = rng.uniform(1.2, 1.8, (H, W)).astype(np.float32)
    got = register_ids(ids, depth, K, CAM)
    as_colour = register_color(color, depth, K, CAM)[..., 0].astype(np.int32)
    # Away from stripe edges the linear colour lookup is exact, and must agree with the nearest id.
    flat = as_colour % 20 == 0
    assert flat.mean() > 0.5 and np.array_equal(got[flat] * 20, as_colour[flat])
    assert not np.array_equal(got, ids)  # registration moved them
    stored = StoredColor(CAM, (W, H))
    assert np.array_equal(stored.ids_to_frame(ids, depth, K), got)
    small = K.resized(W // 2, H // 2)
    assert stored.ids_to_frame(ids, resize_nearest(depth, W // 2, H // 2), small).shape == (H // 2, W // 2)
    assert np.array_equal(
        StoredColor(None, (W, H)).ids_to_frame(ids, depth[::2, ::2], small), resize_nearest(ids, W // 2, H // 2)
    )
