"""A procedural indoor room: walls, floor, ceiling and a rug (stuff), furniture (things).

World axes: z up, the floor at z = 0, the room spans x in [-hx, hx], y in [-hy, hy]. The camera
moves inside `camera_zone` (a central rectangle); furniture keeps out of it by `KEEP_OUT`, so the
camera is never inside or against furniture. Every instance is one Open3D geometry made of parts;
each part (a wall, a table leg, a shade) has its own procedural texture.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from panotaichi.synth.categories import CATEGORY_BY_NAME
from panotaichi.synth.texture import TextureTable, random_texture

KEEP_OUT = 0.6  # metres between the camera zone and any furniture footprint
GAP = 0.05  # metres between furniture footprints


@dataclass
class Instance:
    """One segment of the ground truth: a stuff class or a thing instance."""

    category: str
    segment_id: int
    vertices: list[np.ndarray] = field(default_factory=list)  # per part (V,3) world
    triangles: list[np.ndarray] = field(default_factory=list)  # per part (F,3) part-local indices
    textures: list[TextureTable] = field(default_factory=list)  # per part


@dataclass
class Room:
    half_extent: np.ndarray  # (3,) hx, hy and the ceiling height
    camera_zone: np.ndarray  # (2,) half sizes of the central rectangle the camera stays in
    light: np.ndarray  # (3,) point light position
    instances: list[Instance]


# --- primitive shapes, local coordinates -----------------------------------------------------


def _box(x0, y0, z0, w, d, h):
    m = o3d.geometry.TriangleMesh.create_box(w, d, h).translate((x0, y0, z0))
    return np.asarray(m.vertices), np.asarray(m.triangles)


def _cylinder(cx, cy, z0, r, h):
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=20, split=1)
    m.translate((cx, cy, z0 + h / 2))
    return np.asarray(m.vertices), np.asarray(m.triangles)


def _sphere(cx, cy, cz, r):
    m = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=10).translate((cx, cy, cz))
    return np.asarray(m.vertices), np.asarray(m.triangles)


# Per-category colour boxes (hue, saturation, value) and favourite patterns.
WOOD = ((0.05, 0.11), (0.35, 0.7), (0.35, 0.75))
PALETTE = {
    "wall": ((0.0, 1.0), (0.05, 0.3), (0.7, 0.95)),
    "floor": WOOD,
    "ceiling": ((0.0, 1.0), (0.0, 0.1), (0.85, 1.0)),
    "rug": ((0.0, 1.0), (0.4, 0.8), (0.4, 0.8)),
    "table": WOOD,
    "chair": ((0.0, 1.0), (0.3, 0.8), (0.3, 0.8)),
    "sofa": ((0.0, 1.0), (0.4, 0.9), (0.3, 0.8)),
    "cabinet": WOOD,
    "box": ((0.05, 0.15), (0.3, 0.6), (0.5, 0.8)),
    "lamp": ((0.0, 1.0), (0.1, 0.5), (0.7, 1.0)),
    "bookshelf": WOOD,
    "tv": ((0.0, 1.0), (0.0, 0.2), (0.05, 0.25)),
    "plant": ((0.22, 0.4), (0.5, 0.9), (0.3, 0.7)),
}


def _shape(rng: np.random.Generator, category: str, on_top: bool = False) -> tuple[list, np.ndarray]:
    """Parts (V,F) of one piece of furniture in local coordinates (footprint from (0,0), z up) and
    its size (3,) width, depth, height. `on_top`: the small version that stands on a table."""
    u = rng.uniform
    if category == "table":
        w, d, h = u(0.8, 1.6), u(0.6, 0.9), u(0.7, 0.78)
        legs = [_box(x, y, 0, 0.05, 0.05, h - 0.04) for x in (0.03, w - 0.08) for y in (0.03, d - 0.08)]
        return [_box(0, 0, h - 0.04, w, d, 0.04)] + legs, np.array([w, d, h])
    if category == "chair":
        w, d, s = u(0.4, 0.5), u(0.4, 0.5), u(0.42, 0.48)
        legs = [_box(x, y, 0, 0.04, 0.04, s - 0.05) for x in (0.02, w - 0.06) for y in (0.02, d - 0.06)]
        return [_box(0, 0, s - 0.05, w, d, 0.05), _box(0, 0, s, w, 0.05, u(0.4, 0.5))] + legs, np.array([w, d, s + 0.5])
    if category == "sofa":
        w, d, b = u(1.5, 2.2), u(0.8, 0.95), u(0.38, 0.45)
        return [
            _box(0, 0, 0, w, d, b),
            _box(0, 0, b, w, 0.2, u(0.35, 0.45)),
            _box(0, 0.2, b, 0.2, d - 0.2, 0.2),
            _box(w - 0.2, 0.2, b, 0.2, d - 0.2, 0.2),
        ], np.array([w, d, b + 0.45])
    if category == "cabinet":
        w, d, h = u(0.5, 1.2), u(0.4, 0.6), u(0.6, 1.1)
        return [_box(0, 0, 0, w, d, h)], np.array([w, d, h])
    if category == "bookshelf":
        w, d, h = u(0.8, 1.2), u(0.3, 0.4), u(1.5, 2.0)
        n = int(rng.integers(3, 6))
        parts = [_box(0, 0, 0, 0.03, d, h), _box(w - 0.03, 0, 0, 0.03, d, h), _box(0, 0, 0, w, 0.02, h)]
        parts += [_box(0.03, 0, z, w - 0.06, d, 0.03) for z in np.linspace(0, h - 0.03, n + 1)]
        return parts, np.array([w, d, h])
    if category == "box":
        lo, hi = (0.08, 0.3) if on_top else (0.15, 0.45)
        w, d, h = u(lo, hi), u(lo, hi), u(lo, hi)
        return [_box(0, 0, 0, w, d, h)], np.array([w, d, h])
    if category == "lamp":
        s = u(0.25, 0.35) if on_top else u(0.7, 1.0)  # a table lamp or a floor lamp
        r, pole = 0.2 * s, 1.5 * s
        return [
            _cylinder(r, r, 0, 0.7 * r, 0.03),
            _cylinder(r, r, 0.03, 0.015, pole),
            _cylinder(r, r, pole, r, 0.25 * s + 0.05),
        ], np.array([2 * r, 2 * r, pole + 0.25 * s + 0.05])
    if category == "tv":
        w, h = u(0.6, 1.2), u(0.4, 0.7)
        return [
            _box(0.15 * w, 0.02, 0, 0.7 * w, 0.15, 0.03),
            _box(0.45 * w, 0.06, 0.03, 0.1 * w, 0.04, 0.08),
            _box(0, 0.04, 0.11, w, 0.06, h),
        ], np.array([w, 0.19, h + 0.11])
    if category == "plant":
        r, pot = (u(0.05, 0.09), u(0.08, 0.15)) if on_top else (u(0.1, 0.2), u(0.15, 0.4))
        return [_cylinder(r, r, 0, r, pot), _sphere(r, r, pot + 1.3 * r, 1.6 * r)], np.array(
            [2 * r, 2 * r, pot + 2.9 * r]
        )
    raise ValueError(category)


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _footprint(center: np.ndarray, size: np.ndarray, angle: float) -> np.ndarray:
    """Axis-aligned bounds (xmin, ymin, xmax, ymax) of a rotated footprint."""
    c, s = abs(np.cos(angle)), abs(np.sin(angle))
    ex, ey = (c * size[0] + s * size[1]) / 2, (s * size[0] + c * size[1]) / 2
    return np.array([center[0] - ex, center[1] - ey, center[0] + ex, center[1] + ey])


def _overlaps(a: np.ndarray, b: np.ndarray, margin: float = GAP) -> bool:
    return not (a[2] + margin <= b[0] or b[2] + margin <= a[0] or a[3] + margin <= b[1] or b[3] + margin <= a[1])


def _place(
    inst: Instance, rng: np.random.Generator, parts: list, size: np.ndarray, center: np.ndarray, z0: float, angle: float
) -> None:
    """Rotate the parts about the footprint centre by `angle`, move to `center` at height z0; all
    parts of one call share one texture (one piece of furniture is made of one material)."""
    R = _yaw(angle)
    shift = np.array([size[0] / 2, size[1] / 2, 0.0])
    tex = random_texture(rng, *PALETTE[inst.category])
    for V, F in parts:
        inst.vertices.append((V - shift) @ R.T + np.array([center[0], center[1], z0]))
        inst.triangles.append(F)
        inst.textures.append(tex)


FLOOR_ITEMS = ("table", "chair", "chair", "sofa", "cabinet", "cabinet", "bookshelf", "lamp", "plant", "box")
TOP_ITEMS = {"table": ("box", "lamp", "plant", "box"), "cabinet": ("tv", "box", "lamp", "plant")}


def generate_room(rng: np.random.Generator) -> Room:
    hx, hy, hz = rng.uniform(2.6, 3.4), rng.uniform(2.2, 2.9), rng.uniform(2.6, 3.0)
    zone = np.array([0.6, 0.45])
    keep_out = np.array([-zone[0] - KEEP_OUT, -zone[1] - KEEP_OUT, zone[0] + KEEP_OUT, zone[1] + KEEP_OUT])
    stuff_id = {name: CATEGORY_BY_NAME[name].id * 1000 for name in ("wall", "floor", "ceiling", "rug")}
    instances = [Instance(name, sid) for name, sid in stuff_id.items()]
    wall, floor, ceiling, rug = instances
    t = 0.1  # shell thickness, outside the interior
    for x0, y0, w, d in (
        (-hx - t, -hy - t, t, 2 * hy + 2 * t),
        (hx, -hy - t, t, 2 * hy + 2 * t),
        (-hx, -hy - t, 2 * hx, t),
        (-hx, hy, 2 * hx, t),
    ):
        _place(wall, rng, [_box(x0, y0, 0, w, d, hz)], np.zeros(3), np.zeros(2), 0.0, 0.0)
    _place(floor, rng, [_box(-hx, -hy, -t, 2 * hx, 2 * hy, t)], np.zeros(3), np.zeros(2), 0.0, 0.0)
    _place(ceiling, rng, [_box(-hx, -hy, hz, 2 * hx, 2 * hy, t)], np.zeros(3), np.zeros(2), 0.0, 0.0)
    rw, rd = rng.uniform(1.4, 2.4), rng.uniform(1.2, 2.0)
    _place(
        rug,
        rng,
        [_box(0, 0, 0, rw, rd, 0.01)],
        np.array([rw, rd, 0.01]),
        rng.uniform(-0.3, 0.3, 2),
        0.0,
        rng.uniform(-0.3, 0.3),
    )

    counts: dict[str, int] = {}

    def new_thing(category: str) -> Instance:
        counts[category] = counts.get(category, 0) + 1
        return Instance(category, CATEGORY_BY_NAME[category].id * 1000 + counts[category])

    placed: list[np.ndarray] = []  # footprints on the floor
    n_floor = int(rng.integers(5, 10))
    for _ in range(n_floor):
        category = FLOOR_ITEMS[int(rng.integers(len(FLOOR_ITEMS)))]
        parts, size = _shape(rng, category)
        for _try in range(60):
            if rng.uniform() < 0.75:  # against a wall, facing into the room
                side = int(rng.integers(4))
                angle = (0.0, np.pi / 2, np.pi, -np.pi / 2)[side] + rng.normal(0, 0.03)
                g = rng.uniform(0.02, 0.1) + size[1] / 2
                along = rng.uniform(-1, 1)
                center = (
                    (along * (hx - size[0] / 2), -hy + g),
                    (hx - g, along * (hy - size[0] / 2)),
                    (along * (hx - size[0] / 2), hy - g),
                    (-hx + g, along * (hy - size[0] / 2)),
                )[side]
            else:
                angle = rng.uniform(-np.pi, np.pi)
                center = (rng.uniform(-hx, hx), rng.uniform(-hy, hy))
            center = np.array(center)
            fp = _footprint(center, size, angle)
            inside = fp[0] > -hx and fp[1] > -hy and fp[2] < hx and fp[3] < hy
            if inside and not _overlaps(fp, keep_out, 0.0) and not any(_overlaps(fp, q) for q in placed):
                break
        else:
            continue
        placed.append(fp)
        inst = new_thing(category)
        _place(inst, rng, parts, size, center, 0.0, angle)
        instances.append(inst)
        # small things on tops of tables and cabinets
        if category in TOP_ITEMS and rng.uniform() < 0.8:
            tops: list[np.ndarray] = []
            for _k in range(int(rng.integers(1, 3))):
                small = TOP_ITEMS[category][int(rng.integers(4))]
                sparts, ssize = _shape(rng, small, on_top=True)
                R = _yaw(angle)
                for _t in range(20):
                    local = rng.uniform(-0.5, 0.5, 2) * np.maximum(size[:2] - ssize[:2], 0)
                    c = center + (R[:2, :2] @ local)
                    a = angle + rng.normal(0, 0.2)
                    sfp = _footprint(c, ssize, a)
                    if (
                        sfp[0] >= fp[0]
                        and sfp[1] >= fp[1]
                        and sfp[2] <= fp[2]
                        and sfp[3] <= fp[3]
                        and not any(_overlaps(sfp, q, 0.01) for q in tops)
                    ):
                        tops.append(sfp)
                        sinst = new_thing(small)
                        _place(sinst, rng, sparts, ssize, c, size[2], a)
                        instances.append(sinst)
                        break
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), hz - 0.3])
    return Room(half_extent=np.array([hx, hy, hz]), camera_zone=zone, light=light, instances=instances)
