"""Segmenters by name: the built-in ones, or `module:attribute` for a user's own.

`module:attribute` names a Segmenter (see base.py), or a class or function that makes one when
called with no arguments; the module is imported from sys.path (the current folder included).
"""

from __future__ import annotations

import importlib
import sys

from panotaichi.config import SegmentConfig
from panotaichi.errors import UserError
from panotaichi.segment.base import Segmenter

BUILTIN = ("yolov7-seg", "yolov5s-seg")


def is_builtin(spec: str) -> bool:
    return spec in BUILTIN


def _load_user(spec: str) -> Segmenter:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise UserError(f"--segment {spec!r}: expected a built-in name ({', '.join(BUILTIN)}) or module:attribute")
    if "" not in sys.path:
        sys.path.insert(0, "")  # a module in the current folder, as `python -m` would find it
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # the user's module: any error it raises on import is theirs to fix
        raise UserError(f"--segment {spec!r}: cannot import {module_name} ({type(e).__name__}: {e})") from None
    try:
        obj = getattr(module, attr)
    except AttributeError:
        raise UserError(f"--segment {spec!r}: module {module_name} has no attribute {attr!r}") from None
    if isinstance(obj, type) or (not isinstance(obj, Segmenter) and callable(obj)):
        try:
            obj = obj()
        except Exception as e:
            raise UserError(f"--segment {spec!r}: {attr}() failed ({type(e).__name__}: {e})") from None
    if not isinstance(obj, Segmenter) or not isinstance(obj.categories, dict) or not obj.categories:
        raise UserError(
            f"--segment {spec!r}: not a segmenter (it needs .name, a non-empty .categories dict "
            f"and .segment(rgb) -> PanopticLabels)"
        )
    return obj


def make_segmenter(cfg: SegmentConfig) -> Segmenter:
    """The segmenter `cfg.segmenter` names; UserError (one line) when it cannot be had."""
    spec = cfg.segmenter.strip()
    if is_builtin(spec):
        from panotaichi.segment.yolo import YoloSegmenter  # torch and the labels extra load only here

        return YoloSegmenter(spec, confidence=cfg.confidence, iou=cfg.iou, image_size=cfg.image_size)
    if ":" not in spec:
        raise UserError(
            f"unknown segmenter {spec!r} (built-in: {', '.join(BUILTIN)}; or module:attribute for your own)"
        )
    return _load_user(spec)


def stuff_enabled(cfg: SegmentConfig) -> bool:
    """Whether floor, wall and ceiling come from geometry (`segment.stuff`)."""
    if cfg.stuff not in ("auto", "geometry", "none"):
        raise UserError(f"--stuff {cfg.stuff!r}: expected geometry, none or auto")
    return cfg.stuff == "geometry" or (cfg.stuff == "auto" and is_builtin(cfg.segmenter.strip()))
