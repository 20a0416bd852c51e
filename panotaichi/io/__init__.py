"""Input and output of scenes and labels (see FORMATS.md).

`open_scene(path, ReaderConfig) -> Scene` reads any layout of FORMATS.md (detected by
`detect_layout`, or forced with `ReaderConfig.format`); labels/ `PanopticFolder` and
`PanopticWriter` read and write COCO panoptic folders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from panotaichi.config import ReaderConfig
from panotaichi.errors import ConfigError, InputError
from panotaichi.io.layouts import FILE_LAYOUTS, ReplicaSource, SevenScenesSource, Source
from panotaichi.io.scene import Scene

LAYOUTS = ("replica", "tum", "7scenes", "scannet", "mcap")

# What detect_layout looks for, in this order; quoted in its error message.
_SIGNS = (
    ("replica", "results/frame%06d.jpg"),
    ("tum", "rgb.txt and depth.txt"),
    ("7scenes", "frame-%06d.color.jpg or .color.png"),
    ("scannet", "color/ and depth/ folders"),
    ("mcap", "a .mcap file"),
)


def _mcap_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.mcap"))


def detect_layout(path: str | Path) -> str:
    """The layout name of a scene folder (or .mcap file); InputError listing what was looked for."""
    p = Path(path)
    if not p.exists():
        raise InputError("scene not found", p)
    if p.is_file():
        if p.suffix == ".mcap":
            return "mcap"
        raise InputError("not a scene: a scene is a folder, or a .mcap file", p)
    if any((p / "results").glob("frame*.jpg")):
        return "replica"
    if (p / "rgb.txt").is_file() and (p / "depth.txt").is_file():
        return "tum"
    if any(p.glob("frame-*.color.jpg")) or any(p.glob("frame-*.color.png")):
        return "7scenes"
    if (p / "color").is_dir() and (p / "depth").is_dir():
        return "scannet"
    if _mcap_files(p):
        return "mcap"
    looked = "; ".join(f"{what} ({name})" for name, what in _SIGNS)
    raise InputError(f"no known scene layout; looked for {looked}", p)


def _source(path: Path, layout: str, cfg: ReaderConfig) -> Source:
    if layout == "mcap":
        from panotaichi.io.mcap_source import McapSource  # the mcap packages load only when needed

        if path.is_dir():
            files = _mcap_files(path)
            if len(files) != 1:
                raise InputError(f"expected one .mcap file in the folder, found {len(files)}", path)
            path = files[0]
        return McapSource(path)
    if not path.is_dir():
        raise InputError(f"a {layout} scene is a folder", path)
    if layout == "replica":
        return ReplicaSource(path, center_fix=cfg.replica_center_fix)
    if layout == "7scenes":
        return SevenScenesSource(path, register_color=cfg.register_color)
    return FILE_LAYOUTS[layout](path)


def _check_camera(src: Source) -> None:
    """Intrinsics that project: finite, with positive focal lengths."""
    K = src.intrinsics
    if not (np.all(np.isfinite([K.fx, K.fy, K.cx, K.cy])) and K.fx > 0 and K.fy > 0):
        where = src.details.get("camera")
        raise InputError(
            f"the camera needs finite, positive focal lengths (fx={K.fx:g}, fy={K.fy:g}, cx={K.cx:g}, cy={K.cy:g})",
            where if where and Path(where).exists() else src.root,
        )


def open_scene(path: str | Path, cfg: ReaderConfig | None = None, pseudo_labels: bool = True) -> Scene:
    """Open the scene at `path` (folder or .mcap) with the reader options of `cfg`; pseudo_labels
    False leaves its panoptic_pred/ unread (when a segmenter makes the labels instead)."""
    cfg = cfg or ReaderConfig()
    p = Path(path)
    if cfg.format not in ("auto", "") + LAYOUTS:
        raise ConfigError(f"--format {cfg.format!r}: expected one of auto, {', '.join(LAYOUTS)}")
    if not p.exists():
        raise InputError("scene not found", p)
    layout = detect_layout(p) if cfg.format in ("auto", "") else cfg.format
    src = _source(p, layout, cfg)
    try:
        _check_camera(src)
        if not src.entries:
            raise InputError(f"{layout} scene has no frames", p)
        return Scene(src, cfg, pseudo_labels=pseudo_labels)
    except BaseException:
        src.close()
        raise


__all__ = ["LAYOUTS", "Scene", "detect_layout", "open_scene"]
