"""Renders a procedural Room: colour, z-depth and the ground-truth panoptic ids of one camera."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from panotaichi.synth.categories import CATEGORY_BY_NAME
from panotaichi.synth.raycast import Raycaster
from panotaichi.synth.room import Room
from panotaichi.synth.texture import TextureTable, albedo, shade
from panotaichi.types import Intrinsics, Segment


class RoomRenderer:
    def __init__(self, room: Room, intr: Intrinsics):
        self.room = room
        scene = o3d.t.geometry.RaycastingScene()
        surfaces, tri_surface, textures = 0, [], []
        for inst in room.instances:
            verts, tris, surf = [], [], []
            n = 0
            for V, F, tex in zip(inst.vertices, inst.triangles, inst.textures):
                verts.append(V)
                tris.append(F + n)
                surf.append(np.full(len(F), surfaces))
                n += len(V)
                surfaces += 1
                textures.append(tex)
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(np.concatenate(verts).astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(np.concatenate(tris).astype(np.int32))
            gid = scene.add_triangles(mesh)
            assert gid == len(tri_surface)  # geometry ids are handed out in order
            tri_surface.append(np.concatenate(surf))
        self._tri_offset = np.cumsum([0] + [len(s) for s in tri_surface])[:-1]
        self._tri_surface = np.concatenate(tri_surface)
        self._textures = TextureTable.stack(textures)
        self._segment = np.array([inst.segment_id for inst in room.instances], dtype=np.int32)
        self.segments = {
            inst.segment_id: Segment(inst.segment_id, CATEGORY_BY_NAME[inst.category].id) for inst in room.instances
        }
        self.caster = Raycaster(scene, intr)

    def render(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """c2w (4,4) -> colour (H,W,3) uint8 RGB, depth (H,W) float32 metres, ids (H,W) int32 (0 = void)."""
        hits = self.caster.cast(c2w)
        H, W = hits.depth.shape
        valid = hits.valid.reshape(-1)
        geom = hits.geometry.reshape(-1)[valid]
        surface = self._tri_surface[self._tri_offset[geom] + hits.triangle.reshape(-1)[valid]]
        pts = hits.points.reshape(-1, 3)[valid]
        rgb = np.zeros((H * W, 3))
        rgb[valid] = shade(
            albedo(self._textures, surface, pts),
            pts,
            hits.normal.reshape(-1, 3)[valid],
            hits.view.reshape(-1, 3)[valid],
            self.room.light,
        )
        ids = np.zeros(H * W, dtype=np.int32)
        ids[valid] = self._segment[geom]
        color = np.round(rgb * 255).astype(np.uint8).reshape(H, W, 3)
        return color, hits.depth, ids.reshape(H, W)
