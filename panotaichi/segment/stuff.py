"""Stuff classes (wall, floor, ceiling) from one depth image alone, by plane fitting.

A COCO-80 instance model gives things only; this gives the panoptic map its room shell.
Method: back-project a grid of valid pixels; peel off the dominant planes one after another with
RANSAC (Open3D), each refit by least squares and given its own noise scale (residual / z^2, as
sensor noise grows ~z^2); estimate up from the planes' normals and the upright-camera prior;
classify the planes against up: floor = the lowest horizontal plane well below the camera,
ceiling = the highest one above it, walls = large vertical planes; a stuff plane must be part of
the room's shell (almost no points beyond it). Every pixel takes the class of the plane it lies
on (within that plane's band); a floor or ceiling too small for the first pass is looked for again
among the full-resolution pixels no plane explains. Small components go last.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from panotaichi.types import Intrinsics

STUFF_NAMES = ("wall", "floor", "ceiling")
WALL, FLOOR, CEILING, NONE = 0, 1, 2, -1  # plane classes: positions in STUFF_NAMES, or not stuff
PRIOR_UP = np.array([0.0, -1.0, 0.0])  # an upright OpenCV camera: its y axis points down


@dataclass(frozen=True)
class StuffConfig:
    sample_points: int = 2500  # about this many valid pixels are back-projected for RANSAC
    band_base: float = 0.005  # RANSAC inlier band at zero depth (m)
    band_quad: float = 0.002  # growth of that band per squared metre of depth (m / m^2)
    ransac_points: int = 500  # RANSAC scores its hypotheses on at most this many of the points left
    ransac_iterations: int = 200  # RANSAC hypotheses per plane
    max_planes: int = 8  # planes peeled off one frame at most
    min_plane_frac: float = 0.02  # smallest plane fitted, as a fraction of the samples
    refine_rounds: int = 3  # least-squares refits of each plane, its band re-estimated each time
    fit_min: float = 0.003  # least half-width of a fitted plane's own band (m)
    fit_sigmas: float = 3.0  # a fitted plane's band: this many of its noise scales (times z^2)
    up_tols_deg: tuple[float, ...] = (45.0, 20.0, 10.0)  # horizontal/vertical tolerance of each up pass (deg)
    prior_weight: float = 0.02  # weight of the -y prior in the up fit, as a fraction of the samples
    level_tol_deg: float = 10.0  # a plane within this of horizontal / vertical counts as one (deg)
    floor_min_drop: float = 0.4  # a floor lies at least this far below the camera (m)
    ceiling_min_rise: float = 0.3  # a ceiling lies at least this far above the camera (m)
    wall_min_frac: float = 0.03  # smallest wall, as a fraction of the samples
    max_noise: float = 0.008  # a stuff plane is flat: noise scale at most this (m / m^2; Kinect v1: 1-4e-3)
    shell_margin: float = 0.03  # a point this far beyond a plane (plus its band) lies behind it (m)
    shell_max_frac: float = 0.02  # a shell plane has at most this fraction of the samples behind it
    rescue_points: int = 20000  # about this many unlabelled pixels are searched for a missed floor / ceiling
    rescue_min_frac: float = 0.0002  # smallest floor / ceiling found so, as a fraction of the image
    min_component_frac: float = 0.0002  # components smaller than this fraction of the image are dropped
    seed: int = 0  # Open3D's RANSAC seed: a fixed input gives fixed masks


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray  # (3,) unit, toward the camera (the camera is on the positive side)
    offset: float  # distance of the camera from the plane (m)
    support: float  # fraction of the samples on it
    noise: float  # robust scale of its residuals over z^2 (m / m^2)

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """(...,3) points -> (...) signed distances (m), positive on the camera's side."""
        return pts @ self.normal.astype(pts.dtype) + pts.dtype.type(self.offset)

    def width(self, z: np.ndarray, cfg: StuffConfig) -> np.ndarray:
        """(...) depths (m) -> (...) half-width of this plane's band (m)."""
        return cfg.fit_min + cfg.fit_sigmas * self.noise * z * z


def band(z: np.ndarray, cfg: StuffConfig) -> np.ndarray:
    """(...) depth (m) -> (...) RANSAC inlier half-width (m)."""
    return cfg.band_base + cfg.band_quad * z * z


def backproject(depth: np.ndarray, K: Intrinsics, step: int = 1) -> np.ndarray:
    """depth (H,W) -> (h,w,3) float32 camera points of every step-th pixel (0 where invalid)."""
    d = depth[step // 2 :: step, step // 2 :: step].astype(np.float32)
    rows = np.arange(step // 2, depth.shape[0], step, dtype=np.float32)[:, None]
    cols = np.arange(step // 2, depth.shape[1], step, dtype=np.float32)[None, :]
    x = (cols - np.float32(K.cx)) / np.float32(K.fx) * d
    y = (rows - np.float32(K.cy)) / np.float32(K.fy) * d
    return np.stack([x, y, d], axis=-1)


def _lsq(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (normal (3,), offset) through pts (N,3), N >= 3, camera side positive."""
    c = pts.mean(axis=0)
    n = np.linalg.eigh(np.cov((pts - c).T))[1][:, 0]
    d = -float(n @ c)
    return (n, d) if d >= 0 else (-n, -d)


def refine(pts: np.ndarray, model: np.ndarray, cfg: StuffConfig) -> Plane | None:
    """RANSAC model (4,) -> Plane refit on pts (N,3): first within the RANSAC band, then within
    its own band from the robust noise scale of those residuals; None with under 3 inliers."""
    n, d = model[:3] / np.linalg.norm(model[:3]), float(model[3] / np.linalg.norm(model[:3]))
    z2 = pts[:, 2] ** 2
    inl = np.abs(pts @ n + d) < band(pts[:, 2], cfg)
    for _ in range(cfg.refine_rounds):
        if inl.sum() < 3:
            return None
        n, d = _lsq(pts[inl])
        r = np.abs(pts @ n + d)
        noise = 1.4826 * float(np.median(r[inl] / z2[inl]))  # MAD: a rug, a poster are a minority
        plane = Plane(n, d, 0.0, noise)
        inl = r < plane.width(pts[:, 2], cfg)
    return Plane(n, d, float(inl.mean()), noise)


def fit_planes(pts: np.ndarray, cfg: StuffConfig) -> list[Plane]:
    """pts (N,3) -> the dominant planes, largest first (support = their share of all N); each is
    fitted on the points the earlier ones left outside their bands. Seeds Open3D's global
    generator (its RANSAC has no seed of its own)."""
    wide = band(pts[:, 2], cfg)
    left = np.arange(len(pts))
    need = max(3, int(cfg.min_plane_frac * len(pts)))
    pcd = o3d.geometry.PointCloud()
    o3d.utility.random.seed(cfg.seed)
    planes: list[Plane] = []
    while len(planes) < cfg.max_planes and len(left) >= need:
        sub = left[:: max(1, len(left) // cfg.ransac_points)]  # a spread subset: the refit uses them all
        pcd.points = o3d.utility.Vector3dVector(pts[sub].astype(np.float64))
        model, _ = pcd.segment_plane(float(np.median(wide[sub])), 3, cfg.ransac_iterations)
        plane = refine(pts[left], np.asarray(model), cfg)
        if plane is None or plane.support * len(left) < need:
            break
        planes.append(Plane(plane.normal, plane.offset, plane.support * len(left) / len(pts), plane.noise))
        # a flat plane takes its own band; a rough one (clutter) only the RANSAC band, not the walls behind
        taken = plane.width(pts[left, 2], cfg) if plane.noise <= cfg.max_noise else wide[left]
        left = left[np.abs(plane.distance(pts[left])) >= taken]
    return planes


def estimate_up(planes: list[Plane], cfg: StuffConfig = StuffConfig(), prior: np.ndarray = PRIOR_UP) -> np.ndarray:
    """Up (3,) from the flat planes, weighted by support: the direction nearest the normals of the
    near-horizontal ones, orthogonal to those of the near-vertical ones, pulled to prior (3,)."""
    planes = [p for p in planes if p.noise <= cfg.max_noise]  # a rough fit's normal means little
    prior = prior / np.linalg.norm(prior)
    normals = np.reshape([p.normal for p in planes], (-1, 3))
    support = np.array([p.support for p in planes])
    up = prior
    for tol in np.deg2rad(cfg.up_tols_deg):
        c = np.abs(normals @ up)
        h, v = c > np.cos(tol), c < np.sin(tol)
        # quadratic costs in u: 1 - (u.n)^2 for horizontal normals, (u.n)^2 for vertical ones
        A = cfg.prior_weight * (np.eye(3) - np.outer(prior, prior)) + support[h].sum() * np.eye(3)
        A -= np.einsum("p,pi,pj->ij", support[h], normals[h], normals[h])
        A += np.einsum("p,pi,pj->ij", support[v], normals[v], normals[v])
        up = np.linalg.eigh(A)[1][:, 0]
        up = up if up @ prior >= 0 else -up
    return up


def _is_shell(plane: Plane, pts: np.ndarray, cfg: StuffConfig) -> bool:
    """Whether the plane is flat and at most shell_max_frac of the samples pts (N,3) lie beyond it."""
    if plane.noise > cfg.max_noise:
        return False
    beyond = plane.distance(pts) < -(cfg.shell_margin + plane.width(pts[:, 2], cfg))
    return float(beyond.mean()) <= cfg.shell_max_frac


def _level(plane: Plane, up: np.ndarray, cfg: StuffConfig) -> str:
    """'floor' / 'ceiling' side for a horizontal plane, 'vertical', or '' (slanted)."""
    c, tol = float(plane.normal @ up), np.deg2rad(cfg.level_tol_deg)
    if abs(c) > np.cos(tol):
        return "floor" if c > 0 else "ceiling"  # facing up: below the camera
    return "vertical" if abs(c) < np.sin(tol) else ""


def classify_planes(planes: list[Plane], up: np.ndarray, pts: np.ndarray, cfg: StuffConfig) -> list[int]:
    """Class per plane (WALL, FLOOR, CEILING or NONE) given up (3,) and the samples pts (N,3)."""
    out = [NONE] * len(planes)
    level = [_level(p, up, cfg) for p in planes]
    shell = [_is_shell(p, pts, cfg) for p in planes]
    for i, p in enumerate(planes):
        if level[i] == "vertical" and shell[i] and p.support >= cfg.wall_min_frac:
            out[i] = WALL
    for cls, side, least in ((FLOOR, "floor", cfg.floor_min_drop), (CEILING, "ceiling", cfg.ceiling_min_rise)):
        cand = [i for i, p in enumerate(planes) if level[i] == side and shell[i] and p.offset >= least]
        far = max((planes[i].offset for i in cand), default=0.0)
        for i in cand:  # the farthest level (the floor below a table top), in as many pieces as it came
            if planes[i].offset >= far - cfg.shell_margin:
                out[i] = cls
    return out


def _compete(P: np.ndarray, plane: Plane, cls: int, best: np.ndarray, label: np.ndarray, cfg: StuffConfig) -> None:
    """Give the pixels P (H,W,3) within the plane's band, nearer to it than to any stuff plane
    before (best (H,W) distances), its class in label (H,W); both updated in place."""
    dist = np.abs(plane.distance(P))
    ok = (dist < plane.width(P[..., 2], cfg)) & (dist < best)
    best[ok] = dist[ok]
    label[ok] = cls


def _rescue(
    P: np.ndarray, label: np.ndarray, planes: list[Plane], up: np.ndarray, side: str, pts: np.ndarray, cfg: StuffConfig
) -> Plane | None:
    """A floor / ceiling plane among the unlabelled pixels of P (H,W,3) (label (H,W)) on its side of
    the camera and off the other planes, or None: the lowest / highest height with enough pixels
    within the RANSAC band of it, refit, kept if level and shell. Finds slivers (a strip of
    ceiling at the image's top edge) that are too few samples for RANSAC."""
    valid = (label == NONE) & (P[..., 2] > 0)
    step = max(1, int(np.sqrt(valid.sum() / cfg.rescue_points)))
    q = P[::step, ::step][valid[::step, ::step]]  # (M,3) a grid of the unlabelled pixels
    height = q @ up.astype(np.float32)  # (M,) metres above the camera
    q = q[(height < -cfg.floor_min_drop) if side == "floor" else (height > cfg.ceiling_min_rise)]
    for p in planes:  # only here: an infinite plane also crosses pixels far from its own
        q = q[np.abs(p.distance(q)) >= p.width(q[:, 2], cfg)]
    need = max(3, int(cfg.rescue_min_frac * label.size / step**2))
    if len(q) < need:
        return None
    height = q @ up.astype(np.float32)
    h = np.sort(height)
    w = float(np.median(band(q[:, 2], cfg)))
    count = np.searchsorted(h, h + w) - np.searchsorted(h, h - w)  # (M,) points within w of each height
    dense = np.nonzero(count >= need)[0]
    if not len(dense):
        return None
    top = h[dense[0]] if side == "floor" else h[dense[-1]]
    top = float(np.median(height[np.abs(height - top) < w]))  # the extreme dense height leans outward
    sign = 1.0 if side == "floor" else -1.0  # the normal faces the camera
    plane = refine(q, np.r_[sign * up, -sign * top], cfg)
    if plane is None or plane.support * len(q) < need or _level(plane, up, cfg) != side:
        return None
    return plane if _is_shell(plane, pts, cfg) else None


def _clean(mask: np.ndarray, min_px: int) -> np.ndarray:
    """(H,W) bool without its 8-connected components under min_px pixels."""
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_px
    keep[0] = False
    return keep[lab]


def segment_stuff(
    depth: np.ndarray, K: Intrinsics, cfg: StuffConfig = StuffConfig(), up: np.ndarray | None = None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """geometric_stuff's masks and the up direction (3,) used: `up` when given, else estimated
    (the prior -y where no plane was found)."""
    step = max(1, int(round(np.sqrt(np.count_nonzero(depth > 0) / cfg.sample_points))))
    grid = backproject(depth, K, step).reshape(-1, 3)
    pts = grid[grid[:, 2] > 0]
    planes = fit_planes(pts, cfg) if len(pts) >= 3 else []
    up = estimate_up(planes, cfg) if up is None else np.asarray(up, np.float64) / np.linalg.norm(up)
    classes = classify_planes(planes, up, pts, cfg)
    P = backproject(depth, K)
    best = np.full(depth.shape, np.inf, np.float32)
    label = np.full(depth.shape, NONE, np.int8)
    for plane, cls in zip(planes, classes):
        if cls != NONE:  # things' planes stay out: infinite, they would cut lines through the floor
            _compete(P, plane, cls, best, label, cfg)
    for cls, side in ((FLOOR, "floor"), (CEILING, "ceiling")):
        found = None if cls in classes else _rescue(P, label, planes, up, side, pts, cfg)
        if found is not None:
            _compete(P, found, cls, best, label, cfg)
    min_px = int(cfg.min_component_frac * depth.size)
    return {name: _clean(label == i, min_px) for i, name in enumerate(STUFF_NAMES)}, up


def geometric_stuff(
    depth: np.ndarray, K: Intrinsics, cfg: StuffConfig = StuffConfig(), up: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """depth (H,W) float32 metres, 0 = invalid, in the camera of K (pixel (col,row) has its centre at
    (col,row), OpenCV axes x right, y down, z forward).
    up: (3,) an estimate of the world's up direction in this camera's frame, or None (then estimated
    from the scene, with the prior that the camera is roughly upright, i.e. up is near -y).
    Returns {name: (H,W) bool mask} for each of STUFF_NAMES (all-False masks where the class is
    absent); the masks are disjoint."""
    return segment_stuff(depth, K, cfg, up)[0]
