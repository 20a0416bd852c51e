"""The segmenter interface: an RGB image in, that frame's panoptic labels out, in a declared label set.

A segmenter is any object with

    name: str                              shown in logs and written into panoptic.json
    categories: dict[int, Category]        its label set (COCO panoptic categories)
    segment(rgb) -> PanopticLabels         rgb (H,W,3) uint8; labels at (H,W), per-frame ids

Instance models (YOLO, Mask R-CNN) return scored masks instead: `paint` turns them into one
panoptic frame. `check_labels` is what every segmenter's output must pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Protocol, runtime_checkable

import numpy as np

from panotaichi.errors import UserError
from panotaichi.types import Category, PanopticLabels, Segment


@runtime_checkable
class Segmenter(Protocol):
    name: str
    categories: dict[int, Category]

    def segment(self, rgb: np.ndarray) -> PanopticLabels: ...


@dataclass
class Detection:
    """One instance a model found: category_id in its label set, score in [0, 1], mask (H,W) bool."""

    category_id: int
    score: float
    mask: np.ndarray


def category_color(cid: int) -> tuple[int, int, int]:
    """A fixed colour per category id, for viewers."""
    r, g, b = np.random.default_rng(cid).integers(40, 256, size=3)
    return int(r), int(g), int(b)


def thing_categories(names: Iterable[str], first_id: int = 1) -> dict[int, Category]:
    """Things numbered first_id, first_id + 1, ... in the model's class order."""
    return {i: Category(i, str(n), True, category_color(i)) for i, n in enumerate(names, start=first_id)}


def paint(
    detections: list[Detection], shape: tuple[int, int], categories: dict[int, Category], min_pixels: int = 1
) -> PanopticLabels:
    """Scored masks -> one panoptic frame: the higher score wins where masks overlap; ids 1, 2, ...
    by descending score; a detection left with fewer than `min_pixels` pixels is dropped."""
    ids = np.zeros(shape, dtype=np.int32)
    segments: dict[int, Segment] = {}
    for det in sorted(detections, key=lambda d: -d.score):
        free = det.mask & (ids == 0)
        if free.sum() < max(min_pixels, 1):
            continue
        sid = len(segments) + 1
        ids[free] = sid
        segments[sid] = Segment(sid, det.category_id, score=round(float(det.score), 5))
    return PanopticLabels(ids=ids, segments=segments, categories=categories)


def check_labels(labels, shape: tuple[int, int], categories: dict[int, Category], who: str) -> PanopticLabels:
    """`labels` as a valid PanopticLabels of an image of `shape` (H,W); UserError naming `who` otherwise."""
    if not isinstance(labels, PanopticLabels):
        raise UserError(f"segmenter {who} returned {type(labels).__name__}, not panotaichi.types.PanopticLabels")
    ids = np.asarray(labels.ids)
    if ids.shape != tuple(shape) or not np.issubdtype(ids.dtype, np.integer):
        raise UserError(
            f"segmenter {who} returned ids of shape {ids.shape} and type {ids.dtype}; "
            f"expected an integer array of shape {tuple(shape)}"
        )
    if ids.size and (ids.min() < 0 or ids.max() >= 1 << 24):
        raise UserError(f"segmenter {who} returned segment ids outside [0, 2^24)")
    present = [int(i) for i in np.unique(ids) if i != 0]
    missing = [i for i in present if i not in labels.segments]
    if missing:
        raise UserError(f"segmenter {who} returned ids {missing[:5]} that have no segment")
    unknown = sorted({s.category_id for s in labels.segments.values()} - set(categories))
    if unknown:
        raise UserError(f"segmenter {who} returned category ids {unknown[:5]} outside its label set")
    segments = {i: labels.segments[i] for i in present}
    return PanopticLabels(ids=ids.astype(np.int32, copy=False), segments=segments, categories=categories)
