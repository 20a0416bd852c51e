"""Decoding colour, depth and pose files with errors that name the file and say what is wrong."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from panotaichi.errors import InputError
from panotaichi.geometry import is_valid_pose


def _read_bytes(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError("image not found", path)
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise InputError("image file is empty", path)
    # libjpeg decodes a truncated JPEG with only a warning (grey bottom rows); the end-of-image
    # marker is how to tell.
    if data[:2].tobytes() == b"\xff\xd8" and b"\xff\xd9" not in data[-64:].tobytes():
        raise InputError("truncated JPEG (no end-of-image marker)", path)
    return data


def read_color(path: Path) -> np.ndarray:
    """(H,W,3) uint8 RGB from an image file."""
    bgr = cv2.imdecode(_read_bytes(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError("colour image does not decode", path)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth_png(path: Path, scale: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """(H,W) float32 metres from a uint16 PNG holding value = metres * scale; `invalid` values -> 0."""
    raw = cv2.imdecode(_read_bytes(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError("depth image does not decode", path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        chans = 1 if raw.ndim == 2 else raw.shape[2]
        raise InputError(f"depth must be a single-channel 16-bit PNG, got {chans} channel(s) of {raw.dtype}", path)
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:  # one comparison per value: cheaper than np.isin on a whole frame
        depth[raw == v] = 0.0
    return depth


def check_pose(T: np.ndarray, where: Path, what: str = "pose") -> np.ndarray:
    """T (4,4) camera-to-world; InputError when it has NaN/inf or is not a rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{what}: expected a 4x4 matrix, got shape {T.shape}", where)
    if not np.all(np.isfinite(T)):
        raise InputError(f"{what} has NaN or inf", where)
    if not is_valid_pose(T):
        raise InputError(f"{what} is not a rigid transform (rotation not orthonormal or bottom row not 0 0 0 1)", where)
    return T


def ground_truth_pose(T: np.ndarray, where: Path, what: str = "pose") -> np.ndarray | None:
    """check_pose for a ground-truth pose, except that one with NaN or inf (how ScanNet marks a
    frame its tracker lost) is no ground truth for that frame, not a bad frame: None."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4) and not np.all(np.isfinite(T)):
        return None
    return check_pose(T, where, what)


def read_pose_file(path: Path) -> np.ndarray | None:
    """A camera-to-world 4x4 from a text file of 16 numbers (7-Scenes, ScanNet); None when lost."""
    if not path.is_file():
        raise InputError("pose file not found", path)
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise InputError("pose file holds something other than numbers", path) from None
    if vals.size != 16:
        raise InputError(f"pose file must hold 16 numbers (a 4x4 matrix), found {vals.size}", path)
    return ground_truth_pose(vals.reshape(4, 4), path)


def check_same_size(color: np.ndarray, depth: np.ndarray, depth_path: Path | str) -> None:
    if depth.shape[:2] != color.shape[:2]:
        raise InputError(
            f"depth is {depth.shape[1]}x{depth.shape[0]} but the colour image is {color.shape[1]}x{color.shape[0]}",
            depth_path,
        )


def resize_color(color: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area averaging when shrinking (no aliasing), bilinear when enlarging."""
    if color.shape[1] == width and color.shape[0] == height:
        return color
    shrink = width < color.shape[1] and height < color.shape[0]
    return cv2.resize(color, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_nearest(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Depth and label maps: nearest neighbour, so no value is invented between two surfaces."""
    if img.shape[1] == width and img.shape[0] == height:
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)
