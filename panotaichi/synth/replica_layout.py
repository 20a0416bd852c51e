"""Writing an RGB-D sequence in the Replica (NICE-SLAM) layout of FORMATS.md, and reading its traj.txt.

OUT/results/frame%06d.jpg, OUT/results/depth%06d.png (uint16, metres * 6553.5), OUT/traj.txt
(one camera-to-world 4x4 per line, row-major), OUT/cam_params.json. Parsing traj.txt is the IO
room's (`ReplicaSource`); this module only adds the whole-file check a renderer needs.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from panotaichi.errors import InputError, UserError
from panotaichi.io.images import check_pose
from panotaichi.io.layouts import REPLICA_DEPTH_SCALE as DEPTH_SCALE
from panotaichi.io.layouts import ReplicaSource
from panotaichi.types import Intrinsics

JPEG_QUALITY = 95


# Every file a written scene holds, so that --overwrite removes exactly those (and no stale frame
# of a longer earlier scene survives to be read with the new one).
SCENE_FILES = (
    "results/frame*.jpg",
    "results/depth*.png",
    "traj.txt",
    "cam_params.json",
    "panoptic_gt/*.png",
    "panoptic_gt/panoptic.json",
    "panoptic_pred/*.png",
    "panoptic_pred/panoptic.json",
)


def prepare_output(out_dir: str | Path, overwrite: bool) -> Path:
    """Check that out_dir can take a new scene: absent or empty, or (overwrite) holding a scene,
    whose files are then removed. UserError otherwise."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError("output exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError("output folder is not empty (pass --overwrite to replace the scene in it)", out)
        for pattern in SCENE_FILES:
            for p in out.glob(pattern):
                p.unlink()
    return out


class ReplicaWriter:
    """Writes frames one at a time; traj.txt grows with every frame so a partial run stays readable."""

    def __init__(self, out_dir: str | Path, intr: Intrinsics):
        self.out = Path(out_dir)
        self.results = self.out / "results"
        self.results.mkdir(parents=True, exist_ok=True)
        cam = {
            "camera": {
                "w": intr.width,
                "h": intr.height,
                "fx": intr.fx,
                "fy": intr.fy,
                "cx": intr.cx,
                "cy": intr.cy,
                "scale": DEPTH_SCALE,
            }
        }
        (self.out / "cam_params.json").write_text(json.dumps(cam, indent=4) + "\n")
        self._traj = open(self.out / "traj.txt", "w")

    def write(self, index: int, color: np.ndarray, depth: np.ndarray, c2w: np.ndarray) -> None:
        """color (H,W,3) uint8 RGB; depth (H,W) float metres, 0 = invalid; c2w (4,4)."""
        jpg = self.results / f"frame{index:06d}.jpg"
        png = self.results / f"depth{index:06d}.png"
        if not cv2.imwrite(str(jpg), np.ascontiguousarray(color[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"could not write {jpg}")
        d = np.clip(np.round(np.asarray(depth, dtype=np.float64) * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        if not cv2.imwrite(str(png), d):
            raise OSError(f"could not write {png}")
        self._traj.write(" ".join(f"{v:.18e}" for v in np.asarray(c2w, dtype=np.float64).reshape(-1)) + "\n")
        self._traj.flush()

    def close(self) -> None:
        self._traj.close()

    def __enter__(self) -> "ReplicaWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_replica_trajectory(path: str | Path) -> np.ndarray:
    """traj.txt -> (N,4,4) camera-to-world poses; InputError naming the file and line when one is bad."""
    path = Path(path)
    if not path.is_file():
        raise InputError("trajectory file not found", path)
    poses = ReplicaSource._read_traj(path, 1)
    for i, T in enumerate(poses):
        check_pose(T, path, f"line {i + 1}: pose")
    return poses


def find_cam_params(traj: str | Path) -> Intrinsics | None:
    """Intrinsics of the cam_params.json beside a traj.txt or in its parent folder, if there is one."""
    for folder in (Path(traj).parent, Path(traj).parent.parent):
        path = folder / "cam_params.json"
        if path.is_file():
            try:
                cam = json.loads(path.read_text())["camera"]
                return Intrinsics(
                    float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]), int(cam["w"]), int(cam["h"])
                )
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise InputError(
                    f'expected {{"camera": {{"w","h","fx","fy","cx","cy"}}}} ({type(e).__name__}: {e})', path
                ) from None
    return None
