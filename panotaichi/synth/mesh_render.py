"""`panotaichi render-mesh`: an RGB-D sequence rendered from a vertex-coloured mesh along a
camera-to-world trajectory (traj.txt), written in the Replica layout.

Colour is the mesh's vertex colours interpolated with the barycentric coordinates of each hit;
depth is z-depth. Pixel centres sit at integer coordinates with the principal point as given
(FORMATS.md); see shared/data/README.md for how that compares with Replica's own renders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from panotaichi.errors import InputError, UserError
from panotaichi.io.layouts import REPLICA_DEFAULT
from panotaichi.synth.raycast import Raycaster
from panotaichi.synth.replica_layout import ReplicaWriter, find_cam_params, prepare_output, read_replica_trajectory
from panotaichi.types import Intrinsics


def load_coloured_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> vertices (V,3) float32, triangles (F,3) int32, vertex colours (V,3) float32 in [0,1]."""
    path = Path(path)
    if not path.is_file():
        raise InputError("mesh file not found", path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    if not mesh.has_triangles():
        raise InputError("not a triangle mesh Open3D can read (no faces found)", path)
    if not mesh.has_vertex_colors():
        raise InputError("mesh has no vertex colours", path)
    return (
        np.asarray(mesh.vertices, dtype=np.float32),
        np.asarray(mesh.triangles, dtype=np.int32),
        np.asarray(mesh.vertex_colors, dtype=np.float32),
    )


class MeshRenderer:
    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, intr: Intrinsics):
        """vertices (V,3), triangles (F,3), colors (V,3) in [0,1]."""
        scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(vertices)
        mesh.triangle.indices = o3d.core.Tensor(triangles)
        scene.add_triangles(mesh)
        self.triangles, self.colors = triangles, colors
        self.caster = Raycaster(scene, intr)

    def render(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """c2w (4,4) -> colour (H,W,3) uint8 RGB (black where nothing is hit), depth (H,W) float32 metres."""
        hits = self.caster.cast(c2w)
        valid = hits.valid
        corner_rgb = self.colors[self.triangles[np.where(valid, hits.triangle, 0)]]  # (H,W,3 corners,3)
        weights = np.concatenate([1 - hits.bary.sum(axis=-1, keepdims=True), hits.bary], axis=-1)  # (H,W,3)
        rgb = np.einsum("hwk,hwkc->hwc", weights, corner_rgb) * valid[..., None]
        return np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8), hits.depth


def render_mesh(
    mesh_path: str | Path,
    traj_path: str | Path,
    out_dir: str | Path,
    size: tuple[int, int] | None = None,
    frames: int = 0,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Render the first `frames` poses (0 = all) of traj_path. Intrinsics: the cam_params.json beside
    the trajectory (or in its parent), else Replica's 1200x680 camera; `size` resamples them.
    out_dir: absent or empty, or (overwrite) holding an earlier scene."""
    if frames < 0:
        raise UserError(f"--frames {frames}: must be >= 0")
    poses = read_replica_trajectory(traj_path)
    verts, tris, colors = load_coloured_mesh(mesh_path)
    prepare_output(out_dir, overwrite)
    intr = find_cam_params(traj_path) or REPLICA_DEFAULT
    if size is not None:
        intr = intr.resized(*size)
    poses = poses[:frames] if frames else poses
    renderer = MeshRenderer(verts, tris, colors, intr)
    with ReplicaWriter(out_dir, intr) as out:
        for i, c2w in enumerate(tqdm(poses, desc="render-mesh", unit="frame", disable=not progress)):
            color, depth = renderer.render(c2w)
            out.write(i, color, depth, c2w)
    return Path(out_dir)
