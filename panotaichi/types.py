"""The words every room shares: intrinsics, frames, panoptic labels, renders.

Conventions (see FORMATS.md): poses are camera-to-world 4x4 in OpenCV axes (x right, y down,
z forward); pixel (col, row) has its centre at (col, row); depth is float32 metres, 0 = invalid;
colour is uint8 RGB at the edges and float32 in [0, 1] inside.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:  # the stages' result types, for annotations only (no import cycle)
    from panotaichi.panoptic.lifter import LiftStats
    from panotaichi.slam.core import MapResult
    from panotaichi.slam.tracking import TrackResult


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of `width` x `height` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3,3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def resized(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resampled to `width` x `height`.

        With pixel centres at integer coordinates, the image edge sits at -0.5, so a scale s maps
        a coordinate c to (c + 0.5) * s - 0.5 (not c * s).
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )


@dataclass(frozen=True)
class Category:
    """One class of a COCO panoptic label set."""

    id: int
    name: str
    isthing: bool
    color: tuple[int, int, int] = (0, 0, 0)


@dataclass(frozen=True)
class Segment:
    """One segment of a COCO panoptic annotation."""

    id: int
    category_id: int
    iscrowd: bool = False
    score: float | None = None


@dataclass
class PanopticLabels:
    """A COCO panoptic annotation of one frame.

    ids (H,W) int32: segment id per pixel, 0 = void. segments: id -> Segment.
    """

    ids: np.ndarray
    segments: dict[int, Segment]
    categories: dict[int, Category]

    def semantic(self) -> np.ndarray:
        """(H,W) int32 category id per pixel, -1 = void."""
        lut_ids = np.array([0] + list(self.segments), dtype=np.int64)
        lut_cat = np.array([-1] + [s.category_id for s in self.segments.values()], dtype=np.int32)
        order = np.argsort(lut_ids)
        pos = np.searchsorted(lut_ids[order], self.ids)
        pos = np.clip(pos, 0, len(order) - 1)
        found = lut_ids[order][pos] == self.ids
        return np.where(found, lut_cat[order][pos], -1).astype(np.int32)


@dataclass
class FrameResults:
    """What the pipeline's stages found for one frame, each filling its own fields in turn
    (pipeline/stages.py); the inputs of the Frame stay as the reader made them."""

    pose: np.ndarray | None = None  # (4,4) c2w float64: tracking's estimate
    track: TrackResult | None = None
    map: MapResult | None = None
    lift: LiftStats | None = None  # None: not lifted (geometry only, or shed)
    seconds: dict[str, float] = field(default_factory=dict)  # stage (or "<stage>_wait") -> wall s
    events: list[tuple[str, str]] = field(default_factory=list)  # (level, text) for the .rrd's log


@dataclass
class Frame:
    """One RGB-D frame as a reader yields it; the stages write into `results`, never the inputs.

    color (H,W,3) uint8 RGB; depth (H,W) float32 metres, 0 = invalid; pose_gt (4,4) float64
    camera-to-world or None. stored_color (h,w,3) uint8: the colour image as stored, at its own
    size and camera (see io.registration.StoredColor), when a segmenter needs it; else None.
    """

    index: int  # position in the (sliced) sequence: 0, 1, 2, ...
    frame_id: int  # the frame's own number (from its file name) or its position
    timestamp: float  # seconds where the layout has them, else frame_id
    name: str  # stem used to name per-frame outputs, e.g. "frame000012" or "frame-000012"
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    pose_gt: np.ndarray | None = None
    pseudo_labels: PanopticLabels | None = None
    gt_labels: PanopticLabels | None = None
    stored_color: np.ndarray | None = None
    results: FrameResults = field(default_factory=FrameResults)

    def with_(self, **changes) -> "Frame":
        return replace(self, **changes)


class RenderOutput(NamedTuple):
    """What the splatting kernels render for one camera.

    color (H,W,3), depth (H,W), alpha (H,W): the colour layer and its silhouette;
    semantic (H,W,3), semantic_alpha (H,W): the semantic layer and its silhouette.
    """

    color: "object"
    depth: "object"
    alpha: "object"
    semantic: "object"
    semantic_alpha: "object"
