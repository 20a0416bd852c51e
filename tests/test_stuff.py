"""Geometric stuff (wall, floor, ceiling from depth alone) on analytic rooms and one synthetic scene."""

import numpy as np
import pytest

from panotaichi.config import ReaderConfig, SynthConfig
from panotaichi.eval.panoptic import PanopticAccumulator
from panotaichi.io import open_scene
from panotaichi.segment.stuff import STUFF_NAMES, geometric_stuff, segment_stuff
from panotaichi.synth.generate import synth_intrinsics, synth_scene
from panotaichi.types import PanopticLabels, Segment

K = synth_intrinsics(160, 120)
ROOM = np.array([2.5, 2.0, 2.7])  # half sizes in x and y, ceiling height (m); floor at z = 0
BOX = np.array([[0.9, 0.4, 0.0], [1.5, 1.0, 0.6]])  # an object on the floor: min and max corners (m)
WALL, FLOOR, CEILING, THING = 0, 1, 2, 3


def camera(yaw: float, pitch: float, roll: float, pos=(-0.6, -0.5, 1.4)) -> np.ndarray:
    """(4,4) camera-to-world pose, OpenCV axes, world z up; angles in degrees."""
    y, p, r = np.deg2rad([yaw, pitch, roll])
    fwd = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    x, yy = np.cos(r) * right + np.sin(r) * down, -np.sin(r) * right + np.cos(r) * down
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, yy, fwd], axis=1)
    c2w[:3, 3] = pos
    return c2w


def render(c2w: np.ndarray, walls_only: bool = False, box: bool = True):
    """Ray-cast the room: depth (H,W) float32 (0 where a ray hits nothing) and the true class
    per pixel (H,W) int. walls_only: just the planes x = +hx and y = +hy, as if seen up close."""
    rows, cols = np.mgrid[: K.height, : K.width]
    d = np.stack([(cols - K.cx) / K.fx, (rows - K.cy) / K.fy, np.ones_like(cols, float)], -1) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t = np.full(d.shape[:2], np.inf)
    cls = np.full(d.shape[:2], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        shell = [(0, ROOM[0], WALL), (1, ROOM[1], WALL)]
        if not walls_only:
            shell += [(0, -ROOM[0], WALL), (1, -ROOM[1], WALL), (2, 0.0, FLOOR), (2, ROOM[2], CEILING)]
        for axis, value, c in shell:  # from inside a box, the ray leaves through its nearest face
            ti = (value - o[axis]) / d[..., axis]
            hit = (ti > 0) & (ti < t)
            t[hit], cls[hit] = ti[hit], c
        if box:  # slab test
            t0, t1 = (BOX[0] - o) / d, (BOX[1] - o) / d
            near, far = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
            hit = (near <= far) & (near > 0) & (near < t)
            t[hit], cls[hit] = near[hit], THING
    depth = np.where(np.isfinite(t), t, 0).astype(np.float32)  # d has unit z in the camera: t is depth
    return depth, cls


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return (a & b).sum() / max((a | b).sum(), 1)


def check_room(masks: dict, truth: np.ndarray, need=(WALL, FLOOR, CEILING)) -> None:
    for c in need:
        assert (truth == c).mean() > 0.03, "the view must show every class"
        assert iou(masks[STUFF_NAMES[c]], truth == c) >= 0.9, STUFF_NAMES[c]
    stack = np.stack([masks[n] for n in STUFF_NAMES])
    assert stack.sum(0).max() <= 1  # disjoint
    if (truth == THING).any():  # the box is not stuff, but for its rows at the floor contact
        assert stack[:, truth == THING].any(axis=0).mean() <= 0.05


@pytest.mark.parametrize("noise", [0.0, 0.0015])
def test_box_room_matches_truth(noise):
    depth, truth = render(camera(40, -5, 0))
    assert (truth == THING).mean() > 0.03
    # depth noise grows ~z^2: 0.0015 z^2 is about a Kinect v1 (Khoshelham and Elberink 2012)
    depth = depth + noise * depth**2 * np.random.default_rng(0).standard_normal(depth.shape).astype(np.float32)
    check_room(geometric_stuff(depth, K), truth)


@pytest.mark.parametrize("pitch, roll, seen", [(-20, 20, (WALL, FLOOR)), (20, -20, (WALL, CEILING))])
def test_tilted_camera_finds_up(pitch, roll, seen):
    c2w = camera(40, pitch, roll)
    depth, truth = render(c2w)
    masks, up = segment_stuff(depth, K)
    true_up = c2w[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert np.rad2deg(np.arccos(np.clip(up @ true_up, -1, 1))) < 2.0
    check_room(masks, truth, seen)
    assert not any(masks[STUFF_NAMES[c]].any() for c in (FLOOR, CEILING) if c not in seen)


def test_explicit_up_is_used():
    c2w = camera(40, -10, 70)  # rolled far past what the upright prior can recover
    depth, truth = render(c2w)
    true_up = c2w[:3, :3].T @ np.array([0.0, 0.0, 2.0])  # any length
    masks, used = segment_stuff(depth, K, up=true_up)
    assert np.allclose(used, true_up / 2)
    check_room(masks, truth)
    guessed = geometric_stuff(depth, K)
    assert min(iou(guessed[STUFF_NAMES[c]], truth == c) for c in (WALL, FLOOR, CEILING)) < 0.5


def test_all_invalid_depth_gives_empty_masks():
    masks = geometric_stuff(np.zeros((K.height, K.width), np.float32), K)
    assert set(masks) == set(STUFF_NAMES)
    assert all(m.shape == (K.height, K.width) and m.dtype == bool and not m.any() for m in masks.values())


def test_no_horizontal_plane_gives_no_floor_or_ceiling():
    depth, truth = render(camera(45, 0, 0, pos=(1.3, 1.0, 1.4)), walls_only=True, box=False)
    assert (depth > 0).mean() > 0.5
    masks = geometric_stuff(depth, K)
    assert not masks["floor"].any() and not masks["ceiling"].any()
    assert iou(masks["wall"], truth == WALL) >= 0.9


def test_same_input_same_masks():
    depth, _ = render(camera(30, -15, 5))
    depth = depth + 0.004 * depth**2 * np.random.default_rng(1).standard_normal(depth.shape).astype(np.float32)
    a, b = geometric_stuff(depth, K), geometric_stuff(depth.copy(), K)
    assert all(np.array_equal(a[n], b[n]) for n in STUFF_NAMES)


def test_stuff_pq_on_a_synthetic_scene(tmp_path):
    scene = synth_scene(tmp_path / "scene", SynthConfig(seed=0, frames=8, size="160x120"), progress=False)
    with open_scene(scene, ReaderConfig(prefetch=0)) as s:
        acc = PanopticAccumulator(s.categories)
        ids = {c.name: c.id for c in s.categories.values()}
        for f in s:
            masks = geometric_stuff(f.depth, f.intrinsics)
            pred = np.zeros(f.depth.shape, np.int32)
            for k, name in enumerate(STUFF_NAMES, start=1):
                pred[masks[name]] = k
            segs = {k: Segment(k, ids[n]) for k, n in enumerate(STUFF_NAMES, start=1) if masks[n].any()}
            acc.update(f.gt_labels, PanopticLabels(pred, segs, s.categories))
    per = acc.result()["per_class"]
    assert all(per[ids[n]]["tp"] + per[ids[n]]["fn"] > 0 for n in STUFF_NAMES)  # every class is in view
    pq = [per[ids[n]]["pq"] for n in STUFF_NAMES]
    assert np.mean(pq) >= 95.0, pq  # measured: 99.97
