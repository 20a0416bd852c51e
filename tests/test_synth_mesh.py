"""`panotaichi render-mesh`: vertex-colour interpolation and depth against a numpy reference,
the Replica layout, office0 against its real depth frames, pose convention, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest
from conftest import require_shared
from test_synth import reprojection_rel_error

from panotaichi.cli import main
from panotaichi.io import open_scene
from panotaichi.synth.mesh_render import render_mesh
from panotaichi.types import Intrinsics

TRI = np.array([[-2.0, -1.5, 3.0], [2.5, -1.0, 4.0], [0.0, 2.0, 2.5]])  # camera frame, in view
RGB = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def _write_mesh(path, vertices, triangles, colors=None):
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    if colors is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(colors)
    assert o3d.io.write_triangle_mesh(str(path), m)


def _write_traj(path, poses):
    path.write_text("".join(" ".join(f"{v:.17g}" for v in T.reshape(-1)) + "\n" for T in poses))


def _pose(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def test_colour_and_depth_match_a_numpy_reference(tmp_path):
    """One RGB triangle seen by a moved camera: each pixel's z-depth and interpolated colour equal
    the ray-plane intersection and the barycentric blend computed independently here."""
    c2w = _pose(0.2, [0.3, -0.1, 0.5])
    world = TRI @ c2w[:3, :3].T + c2w[:3, 3]  # place the triangle so that this camera sees it at TRI
    _write_mesh(tmp_path / "tri.ply", world, [[0, 1, 2]], RGB)
    _write_traj(tmp_path / "traj.txt", [c2w])
    (tmp_path / "cam_params.json").write_text(
        '{"camera": {"w": 40, "h": 30, "fx": 30.0, "fy": 32.0, "cx": 19.5, "cy": 14.0, "scale": 6553.5}}'
    )
    render_mesh(tmp_path / "tri.ply", tmp_path / "traj.txt", tmp_path / "out", progress=False)

    depth = cv2.imread(str(tmp_path / "out/results/depth000000.png"), cv2.IMREAD_UNCHANGED) / 6553.5
    color = cv2.imread(str(tmp_path / "out/results/frame000000.jpg"))[..., ::-1].astype(float)
    rows, cols = np.mgrid[0:30, 0:40]
    d = np.stack([(cols - 19.5) / 30.0, (rows - 14.0) / 32.0, np.ones_like(cols, float)], -1)  # pixel centres
    n = np.cross(TRI[1] - TRI[0], TRI[2] - TRI[0])
    z = (n @ TRI[0]) / (d @ n)  # ray-plane intersection in the camera frame, z of d is 1
    p = d * z[..., None]
    A = np.stack([TRI[1] - TRI[0], TRI[2] - TRI[0]], 1)  # p = p0 + u e1 + v e2
    uv = np.linalg.lstsq(A, (p - TRI[0]).reshape(-1, 3).T, rcond=None)[0].T.reshape(30, 40, 2)
    w = np.concatenate([1 - uv.sum(-1, keepdims=True), uv], -1)
    inner = np.all(w > 0.05, axis=-1)  # away from the edges, where rounding decides hit or miss
    assert inner.sum() > 150
    np.testing.assert_allclose(depth[inner], z[inner], atol=1 / 6553.5)
    expect = (w @ RGB) * 255
    assert np.median(np.abs(color[inner] - expect[inner])) < 3  # JPEG
    assert np.all(depth[w.min(-1) < -0.05] == 0)  # outside the triangle: no hit


def test_render_mesh_writes_a_replica_scene(tmp_path, capsys):
    box = o3d.geometry.TriangleMesh.create_box(4, 4, 3).translate((-2, -2, -1.5))
    box.vertex_colors = o3d.utility.Vector3dVector(np.random.default_rng(0).uniform(size=(8, 3)))
    o3d.io.write_triangle_mesh(str(tmp_path / "box.ply"), box)
    poses = [_pose(0.05 * i, [0.02 * i, 0, 0]) for i in range(12)]
    _write_traj(tmp_path / "traj.txt", poses)
    assert (
        main(
            [
                "render-mesh",
                str(tmp_path / "box.ply"),
                str(tmp_path / "traj.txt"),
                str(tmp_path / "out"),
                "--size",
                "60x34",
                "--frames",
                "11",
            ]
        )
        == 0
    )
    sc = open_scene(tmp_path / "out")
    assert len(sc) == 11 and sc.intrinsics == Intrinsics(600, 600, 599.5, 339.5, 1200, 680).resized(60, 34)
    a, b = sc.frame(0), sc.frame(10)
    np.testing.assert_allclose(b.pose_gt, poses[10], atol=1e-12)
    assert np.all(a.depth > 0)  # inside the box every ray hits a wall
    err = reprojection_rel_error(a.depth, a.pose_gt, b.depth, b.pose_gt, sc.intrinsics.K)
    assert np.median(err) < 0.02
    sc.close()


def test_office0_depth_matches_the_real_frames(tmp_path):
    """Rendered at full size with FORMATS.md's pixel convention and cx = 599.5 as given; the data
    README measures 0.14 cm median for this (0.015 cm with cx = 599.0)."""
    root = require_shared("replica-office0-sample")
    render_mesh(root / "office0_mesh.ply", root / "office0/traj.txt", tmp_path / "out", frames=4, progress=False)
    for i in range(4):
        real = cv2.imread(str(root / f"office0/results/depth{i:06d}.png"), cv2.IMREAD_UNCHANGED) / 6553.5
        ours = cv2.imread(str(tmp_path / f"out/results/depth{i:06d}.png"), cv2.IMREAD_UNCHANGED) / 6553.5
        both = (real > 0) & (ours > 0)
        assert both.mean() > 0.99
        assert np.median(np.abs(real - ours)[both]) < 0.002  # metres


def test_pose_convention_on_rendered_office0(tmp_path):
    root = require_shared("replica-office0-sample")
    render_mesh(
        root / "office0_mesh.ply",
        root / "office0/traj.txt",
        tmp_path / "out",
        size=(120, 68),
        frames=11,
        progress=False,
    )
    sc = open_scene(tmp_path / "out")
    a, b = sc.frame(0), sc.frame(10)
    err = reprojection_rel_error(a.depth, a.pose_gt, b.depth, b.pose_gt, sc.intrinsics.K)
    assert len(err) > 0.3 * a.depth.size and np.median(err) < 0.02
    sc.close()


@pytest.mark.parametrize(
    "case, message",
    [
        ("no_mesh", "mesh file not found"),
        ("no_colours", "mesh has no vertex colours"),
        ("not_a_mesh", "no faces found"),
        ("no_traj", "trajectory file not found"),
        ("nan_pose", "line 2: pose has NaN or inf"),
        ("short_line", "line 1: expected 16 numbers"),
        ("bad_size", "--size '0x10'"),
    ],
)
def test_bad_input_gives_one_line_error(tmp_path, capsys, case, message):
    mesh, traj = tmp_path / "m.ply", tmp_path / "traj.txt"
    _write_mesh(mesh, TRI, [[0, 1, 2]], None if case == "no_colours" else RGB)
    poses = [np.eye(4), np.eye(4)]
    if case == "nan_pose":
        poses[1][0, 3] = np.nan
    _write_traj(traj, poses)
    if case == "short_line":
        traj.write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n")
    if case == "no_mesh":
        mesh.unlink()
    if case == "not_a_mesh":
        mesh.write_text("ply\ngarbage\n")
    if case == "no_traj":
        traj.unlink()
    args = ["render-mesh", str(mesh), str(traj), str(tmp_path / "out")] + (
        ["--size", "0x10"] if case == "bad_size" else []
    )
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
