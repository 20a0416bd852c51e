"""The file-based scene layouts of FORMATS.md: Replica (NICE-SLAM), TUM RGB-D, 7-Scenes, ScanNet.

Each layout is a `Source`: the native intrinsics, a cheap list of `Entry`s (one per frame, found
when the scene is opened without decoding any image) and `load(entry)`, which decodes one frame.
Slicing, resizing, labels and prefetching are the Scene's job (scene.py), the same for all.
"""

from __future__ import annotations

import bisect
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from panotaichi.errors import InputError
from panotaichi.geometry import make_pose, quat_to_rotmat
from panotaichi.io.images import (
    check_same_size,
    ground_truth_pose,
    read_color,
    read_depth_png,
    read_pose_file,
    resize_color,
)
from panotaichi.io.registration import SEVEN_SCENES_COLOR, ColorCamera
from panotaichi.types import Intrinsics


@dataclass
class Entry:
    """What is known about a frame before decoding it."""

    frame_id: int
    timestamp: float
    name: str  # stem for per-frame outputs and label files
    color: Any  # a Path (file layouts) or whatever the source needs to find the colour image
    depth: Any
    pose: Any = None  # a (4,4) array, a Path to a pose file, or None


class Source:
    """A scene layout: native camera, frame list, and how to decode one frame."""

    layout: str
    root: Path  # the scene folder; panoptic_pred/ and panoptic_gt/ sit in it
    intrinsics: Intrinsics
    entries: list[Entry]
    has_poses: bool
    details: dict[str, str] = {}  # layout-specific facts `info` shows (topics, where the camera came from)
    color_camera: ColorCamera | None = None  # set where the stored colour comes from another camera

    def load(self, e: Entry) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """-> colour (H,W,3) uint8 RGB as stored (in `color_camera` where set), depth (H,W) float32 m,
        `self.pose(e)`, at native size."""
        raise NotImplementedError

    def pose(self, e: Entry) -> np.ndarray | None:
        """The ground-truth (4,4) c2w of one frame without decoding its images; None where there is
        none or it is marked lost (not finite); InputError when it is broken."""
        return None

    def close(self) -> None:
        pass


def _frame_number(name: str) -> int:
    """The last run of digits in a file name: frame000012.jpg -> 12, frame-000012.color.png -> 12."""
    digits = re.findall(r"\d+", name)
    return int(digits[-1]) if digits else -1


def _check_native(color: np.ndarray, K: Intrinsics, path: Path) -> None:
    if color.shape[1] != K.width or color.shape[0] != K.height:
        raise InputError(
            f"image is {color.shape[1]}x{color.shape[0]} but the scene's camera is {K.width}x{K.height}", path
        )


def _read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise InputError("holds something other than numbers", path) from None
    if vals.size != rows * cols or not np.all(np.isfinite(vals)):
        raise InputError(f"expected {rows * cols} finite numbers (a {rows}x{cols} matrix), found {vals.size}", path)
    return vals.reshape(rows, cols)


def _intrinsics_from_K(K: np.ndarray, width: int, height: int) -> Intrinsics:
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))


PROBES = 5  # frames tried where a scene-wide fact is read off one frame, so a bad first frame can be skipped


def first_decoded(items: list, read):
    """read(item) of the first of `items` that decodes; the first InputError when none of the
    first PROBES does."""
    first_error = None
    for item in items[:PROBES]:
        try:
            return read(item)
        except InputError as e:
            first_error = first_error or e
    raise first_error


def _image_size(paths: list[Path], read=read_color) -> tuple[int, int]:
    """(width, height) of the first of `paths` that decodes: the scene's native size."""
    return tuple(first_decoded(paths, read).shape[1::-1])


def _numbered(folder: Path, pattern: str) -> list[Path]:
    """Files matching `pattern` sorted by their frame number (so 10.jpg comes after 9.jpg)."""
    return sorted(folder.glob(pattern), key=lambda p: (_frame_number(p.name), p.name))


# ------------------------------------------------------------------------------------------ Replica

REPLICA_DEFAULT = Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_DEPTH_SCALE = 6553.5


class ReplicaSource(Source):
    """NICE-SLAM's Replica: results/frame%06d.jpg, results/depth%06d.png, traj.txt (one c2w per line).

    Intrinsics are those of cam_params.json as written (cx = 599.5 for 1200 wide, the NICE-SLAM /
    SplaTAM convention). With `center_fix`, cx and cy are lowered by 0.5: the renders of the
    Replica meshes put pixel centres at (col + 0.5, row + 0.5), so in this project's
    centre-at-(col, row) convention their true principal point is (W-1)/2 - 0.5 (see
    shared/data/README.md: depth agreement improves from 0.14 cm to 0.015 cm median).
    """

    layout = "replica"

    def __init__(self, root: Path, center_fix: bool = False):
        self.root = root
        results = root / "results"
        colors = _numbered(results, "frame*.jpg")
        if not colors:
            raise InputError("not a Replica scene: no results/frame%06d.jpg", root)
        K, self.depth_scale, cam_from = self._camera(root, colors)
        self.details = {"camera": cam_from + (", cx/cy - 0.5 (replica_center_fix)" if center_fix else "")}
        if center_fix:
            K = Intrinsics(K.fx, K.fy, K.cx - 0.5, K.cy - 0.5, K.width, K.height)
        self.intrinsics = K
        traj = root / "traj.txt"
        poses = self._read_traj(traj, len(colors)) if traj.is_file() else None
        self.has_poses = poses is not None
        self._traj = traj
        self.entries = []
        for p in colors:
            fid = _frame_number(p.name)
            if poses is not None and fid >= len(poses):
                raise InputError(f"truncated: {len(poses)} poses but frame {p.name} needs line {fid + 1}", traj)
            self.entries.append(
                Entry(
                    fid,
                    float(fid),
                    p.stem,
                    p,
                    results / f"depth{p.stem[5:]}.png",
                    None if poses is None else (fid, poses[fid]),
                )
            )

    @staticmethod
    def _camera(root: Path, colors: list[Path]) -> tuple[Intrinsics, float, str]:
        for folder in (root, root.parent):
            path = folder / "cam_params.json"
            if path.is_file():
                try:
                    cam = json.loads(path.read_text())["camera"]
                    K = Intrinsics(
                        float(cam["fx"]),
                        float(cam["fy"]),
                        float(cam["cx"]),
                        float(cam["cy"]),
                        int(cam["w"]),
                        int(cam["h"]),
                    )
                    scale = float(cam.get("scale", REPLICA_DEPTH_SCALE))
                except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                    raise InputError(
                        f'expected {{"camera": {{"w","h","fx","fy","cx","cy"}}}} ({type(e).__name__}: {e})', path
                    ) from None
                if not (np.isfinite(scale) and scale > 0):
                    raise InputError(f"depth scale must be a positive number of units per metre, got {scale:g}", path)
                w, h = _image_size(colors)
                if (w, h) != (K.width, K.height):
                    raise InputError(f"camera is {K.width}x{K.height} but the frames are {w}x{h}", path)
                return K, scale, str(path)
        w, h = _image_size(colors)
        K = REPLICA_DEFAULT
        if (w, h) != (K.width, K.height):
            raise InputError(
                f"no cam_params.json here or in the parent folder, and the images are {w}x{h}, "
                f"not the Replica default {K.width}x{K.height}",
                root,
            )
        return K, REPLICA_DEPTH_SCALE, "Replica default"

    @staticmethod
    def _read_traj(path: Path, n_frames: int) -> np.ndarray:
        """(N,4,4) poses, one per line; a line with NaN is kept (that frame has no ground truth)."""
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        poses = np.empty((len(lines), 4, 4))
        for i, line in enumerate(lines):
            try:
                vals = [float(v) for v in line.split()]
            except ValueError:
                raise InputError(f"line {i + 1}: not numbers: {line[:60]!r}", path) from None
            if len(vals) != 16:
                raise InputError(f"line {i + 1}: expected 16 numbers (a row-major 4x4), found {len(vals)}", path)
            poses[i] = np.reshape(vals, (4, 4))
        if len(poses) < n_frames:
            raise InputError(f"truncated: {len(poses)} poses for {n_frames} frames", path)
        return poses

    def load(self, e: Entry):
        color = read_color(e.color)
        _check_native(color, self.intrinsics, e.color)
        depth = read_depth_png(e.depth, self.depth_scale)
        check_same_size(color, depth, e.depth)
        return color, depth, self.pose(e)

    def pose(self, e: Entry) -> np.ndarray | None:
        if e.pose is None:
            return None
        line, T = e.pose
        return ground_truth_pose(T, self._traj, f"line {line + 1}: pose")


# ------------------------------------------------------------------------------------------ TUM

# Calibrated colour intrinsics of the three Freiburg Kinects (TUM RGB-D "file formats" page).
TUM_CAMERAS = {
    "1": (517.3, 516.5, 318.6, 255.3),
    "2": (520.9, 521.0, 325.1, 249.7),
    "3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT = 0.02  # seconds, as TUM's associate.py


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    """rgb.txt / depth.txt: `timestamp filename` lines, # comments."""
    if not path.is_file():
        raise InputError("file list not found", path)
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise InputError(f"line {lineno}: expected 'timestamp filename'", path) from None
    return out


def nearest_index(stamps: list[float], t: float) -> int:
    """Index of the stamp nearest t in a sorted list."""
    i = bisect.bisect_left(stamps, t)
    if i == 0:
        return 0
    if i == len(stamps):
        return len(stamps) - 1
    return i if stamps[i] - t < t - stamps[i - 1] else i - 1


class TumSource(Source):
    """TUM RGB-D: rgb.txt / depth.txt / groundtruth.txt, each colour frame paired with the depth and
    the ground-truth pose nearest in time (within TUM_MAX_DT). With ground truth present, colour
    frames without a pose that near are left out, as in TUM's own evaluation."""

    layout = "tum"

    def __init__(self, root: Path):
        self.root = root
        rgb = _read_tum_list(root / "rgb.txt")
        dep = sorted(_read_tum_list(root / "depth.txt"))
        if not rgb:
            raise InputError("no frames listed", root / "rgb.txt")
        if not dep:
            raise InputError("no frames listed", root / "depth.txt")
        self.intrinsics, cam_from = self._camera(root, [root / name for _, name in rgb])
        self.details = {"camera": cam_from}
        gt_path = root / "groundtruth.txt"
        gt_t, gt_line, gt_vals = self._read_groundtruth(gt_path) if gt_path.is_file() else ([], [], [])
        self.has_poses = bool(gt_t)
        self._gt_path = gt_path
        dep_t = [t for t, _ in dep]
        self.entries = []
        for i, (t, name) in enumerate(rgb):
            j = nearest_index(dep_t, t)
            if abs(dep_t[j] - t) > TUM_MAX_DT:
                continue
            pose = None
            if self.has_poses:
                k = nearest_index(gt_t, t)
                if abs(gt_t[k] - t) > TUM_MAX_DT:
                    continue
                pose = (gt_line[k], gt_vals[k])
            self.entries.append(Entry(i, t, Path(name).stem, root / name, root / dep[j][1], pose))
        if not self.entries:
            raise InputError(
                f"no colour frame has a depth frame{' and a pose' if self.has_poses else ''} within {TUM_MAX_DT} s",
                root,
            )

    @staticmethod
    def _camera(root: Path, colors: list[Path]) -> tuple[Intrinsics, str]:
        w, h = _image_size(colors)
        path = root / "intrinsics.txt"
        if path.is_file():
            vals = _read_matrix(path, 1, 4)[0]
            return Intrinsics(*map(float, vals), w, h), str(path)
        m = re.search(r"(?:freiburg|fr)([123])", root.resolve().name.lower())
        if m is None:
            raise InputError(
                "cannot tell the camera: no intrinsics.txt ('fx fy cx cy') and the folder name "
                "has no Freiburg id (freiburg1/fr1, fr2, fr3)",
                root,
            )
        return Intrinsics(*TUM_CAMERAS[m.group(1)], w, h), f"Freiburg {m.group(1)} (from the folder name)"

    @staticmethod
    def _read_groundtruth(path: Path):
        """Sorted stamps, their line numbers and raw `tx ty tz qx qy qz qw` (NaN checked per frame)."""
        rows = []
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            try:
                vals = [float(v) for v in line.split()]
            except ValueError:
                raise InputError(f"line {lineno}: not numbers: {line[:60]!r}", path) from None
            if len(vals) != 8:
                raise InputError(f"line {lineno}: expected 8 numbers 't tx ty tz qx qy qz qw'", path)
            rows.append((vals[0], lineno, np.array(vals[1:])))
        rows.sort(key=lambda r: r[0])
        return [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows]

    def load(self, e: Entry):
        color = read_color(e.color)
        _check_native(color, self.intrinsics, e.color)
        depth = read_depth_png(e.depth, TUM_DEPTH_SCALE)
        check_same_size(color, depth, e.depth)
        return color, depth, self.pose(e)

    def pose(self, e: Entry) -> np.ndarray | None:
        if e.pose is None:
            return None
        line, v = e.pose
        if not np.all(np.isfinite(v)):
            return None
        return ground_truth_pose(make_pose(quat_to_rotmat(v[3:]), v[:3]), self._gt_path, f"line {line}: pose")


# ------------------------------------------------------------------------------------------ 7-Scenes

SEVEN_SCENES_DEFAULT = (585.0, 585.0, 320.0, 240.0)


class SevenScenesSource(Source):
    """Microsoft 7-Scenes: frame-%06d.color.{jpg,png}, .depth.png (mm; 0 and 65535 invalid), .pose.txt.

    The intrinsics are the depth camera's. With `register_color`, `color_camera` says where the
    stored colour comes from (`SEVEN_SCENES_COLOR`), and the Scene resamples colour and labels into
    the depth camera: the Kinect's two sensors are not registered.
    """

    layout = "7scenes"

    def __init__(self, root: Path, register_color: bool = True):
        self.root = root
        self.color_camera = SEVEN_SCENES_COLOR if register_color else None
        colors = _numbered(root, "frame-*.color.jpg") or _numbered(root, "frame-*.color.png")
        if not colors:
            raise InputError("not a 7-Scenes scene: no frame-%06d.color.jpg or .png", root)
        w, h = _image_size(colors)
        path = root / "camera-intrinsics.txt"
        K = _read_matrix(path, 3, 3) if path.is_file() else None
        fx, fy, cx, cy = SEVEN_SCENES_DEFAULT if K is None else (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        self.intrinsics = Intrinsics(float(fx), float(fy), float(cx), float(cy), w, h)
        self.details = {
            "camera": str(path) if K is not None else "7-Scenes default",
            "colour": "registered to depth" if register_color else "as stored",
        }
        self.entries = []
        for p in colors:
            stem = p.name.split(".")[0]  # frame-000012
            fid = _frame_number(stem)
            self.entries.append(Entry(fid, float(fid), stem, p, root / f"{stem}.depth.png", root / f"{stem}.pose.txt"))
        # Poses are optional as a whole; once the first frame has one, every frame must.
        self.has_poses = self.entries[0].pose.is_file()

    def load(self, e: Entry):
        color = read_color(e.color)
        _check_native(color, self.intrinsics, e.color)
        depth = read_depth_png(e.depth, 1000.0, invalid=(0, 65535))
        check_same_size(color, depth, e.depth)
        return color, depth, self.pose(e)

    def pose(self, e: Entry) -> np.ndarray | None:
        return read_pose_file(e.pose) if self.has_poses else None


# ------------------------------------------------------------------------------------------ ScanNet


class ScanNetSource(Source):
    """Exported ScanNet: color/%d.jpg, depth/%d.png (mm), pose/%d.txt, intrinsic/intrinsic_depth.txt.

    ScanNet's colour (1296x968) is larger than its depth (640x480), and intrinsic_depth.txt
    describes the depth camera, so the colour is resized to the depth size: the scene's native
    size is the depth's.
    """

    layout = "scannet"

    def __init__(self, root: Path):
        self.root = root
        colors = _numbered(root / "color", "*.jpg")
        if not colors:
            raise InputError("not a ScanNet scene: no color/%d.jpg", root)
        kpath = root / "intrinsic" / "intrinsic_depth.txt"
        if not kpath.is_file():
            raise InputError("intrinsics not found", kpath)
        K = _read_matrix(kpath, 4, 4)
        w, h = _image_size(
            [root / "depth" / f"{p.stem}.png" for p in colors], read=lambda path: read_depth_png(path, 1000.0)
        )
        self.intrinsics = _intrinsics_from_K(K, w, h)
        self.details = {"camera": str(kpath), "colour": "resized to the depth size"}
        self.entries = [
            Entry(
                _frame_number(p.stem),
                float(_frame_number(p.stem)),
                p.stem,
                p,
                root / "depth" / f"{p.stem}.png",
                root / "pose" / f"{p.stem}.txt",
            )
            for p in colors
        ]
        self.has_poses = (root / "pose").is_dir()

    def load(self, e: Entry):
        depth = read_depth_png(e.depth, 1000.0)
        _check_native(depth, self.intrinsics, e.depth)
        color = resize_color(read_color(e.color), depth.shape[1], depth.shape[0])
        return color, depth, self.pose(e)

    def pose(self, e: Entry) -> np.ndarray | None:
        return read_pose_file(e.pose) if self.has_poses else None


FILE_LAYOUTS = {"replica": ReplicaSource, "tum": TumSource, "7scenes": SevenScenesSource, "scannet": ScanNetSource}
