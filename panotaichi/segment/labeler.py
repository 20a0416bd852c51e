"""One frame's pseudo-labels: a segmenter on the stored colour, stuff from the depth, labels in both frames.

`FrameLabeler.label(frame, stored)` runs the segmenter on the colour image as stored (what
`panotaichi label` writes to panoptic_pred/), adds floor, wall and ceiling from the depth where
the segmenter left pixels unlabelled (the model's things take precedence), and returns the
labels in the stored image's pixels and in the frame's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from panotaichi.io.registration import StoredColor
from panotaichi.segment import stuff
from panotaichi.segment.base import Segmenter, category_color, check_labels
from panotaichi.segment.stuff import STUFF_NAMES
from panotaichi.types import Category, Frame, PanopticLabels, Segment


@dataclass
class FrameLabels:
    """stored: labels at the stored colour's pixels (for panoptic_pred/); frame: at the frame's."""

    stored: PanopticLabels
    frame: PanopticLabels


def with_stuff_categories(categories: dict[int, Category]) -> dict[int, Category]:
    """The label set plus wall / floor / ceiling as stuff, reusing a class of that name if present."""
    out = dict(categories)
    names = {c.name for c in out.values()}
    next_id = max(out, default=0) + 1
    for name in STUFF_NAMES:
        if name not in names:
            out[next_id] = Category(next_id, name, False, category_color(next_id))
            next_id += 1
    return out


class FrameLabeler:
    """segmenter: a Segmenter; stuff: add floor / wall / ceiling from the frame's depth."""

    def __init__(self, segmenter: Segmenter, stuff: bool):
        self.segmenter = segmenter
        self.stuff = stuff
        self.categories = with_stuff_categories(segmenter.categories) if stuff else dict(segmenter.categories)
        self._stuff_ids = {c.name: c.id for c in self.categories.values() if c.name in STUFF_NAMES}
        self.name = f"{segmenter.name} + geometric stuff" if stuff else segmenter.name

    def label(self, frame: Frame, stored: StoredColor) -> FrameLabels:
        """Labels for `frame`, whose `stored_color` must be set; `stored` maps its pixels to the frame's."""
        rgb = frame.stored_color
        labels = check_labels(
            self.segmenter.segment(rgb), rgb.shape[:2], self.segmenter.categories, self.segmenter.name
        )
        labels = replace(labels, categories=self.categories)
        if self.stuff:
            depth, K = stored.depth_to_stored(frame.depth, frame.intrinsics, (rgb.shape[1], rgb.shape[0]))
            labels = self._add_stuff(labels, depth, K)
        ids = stored.ids_to_frame(labels.ids, frame.depth, frame.intrinsics)
        return FrameLabels(stored=labels, frame=replace(labels, ids=ids))

    def _add_stuff(self, labels: PanopticLabels, depth: np.ndarray, K) -> PanopticLabels:
        ids = labels.ids.copy()
        segments = dict(labels.segments)
        next_id = max(segments, default=0) + 1
        for name, mask in stuff.geometric_stuff(depth, K).items():
            free = mask & (ids == 0)
            if name in self._stuff_ids and free.any():
                ids[free] = next_id
                segments[next_id] = Segment(next_id, self._stuff_ids[name])
                next_id += 1
        return PanopticLabels(ids=ids, segments=segments, categories=labels.categories)
