"""2D panoptic segmentation of the input frames: the pseudo-labels PanoSLAM lifts into the map.

base.py      the Segmenter interface, `paint` for instance models, `check_labels`
registry.py  segmenters by name: the built-in YOLO models, or `module:attribute`
yolo.py      the built-in COCO-80 instance segmenters (the `labels` extra)
stuff.py     floor, wall and ceiling from the depth image by plane fitting
labeler.py   one frame's labels: segmenter + stuff, in the stored image's pixels and the frame's
"""

from panotaichi.segment.base import Detection, Segmenter, check_labels, paint
from panotaichi.segment.labeler import FrameLabeler, FrameLabels
from panotaichi.segment.registry import BUILTIN, make_segmenter, stuff_enabled

__all__ = [
    "BUILTIN",
    "Detection",
    "FrameLabeler",
    "FrameLabels",
    "Segmenter",
    "check_labels",
    "make_segmenter",
    "paint",
    "stuff_enabled",
]
