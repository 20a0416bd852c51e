"""Panoptic reconstruction: MaskFormer head, Hungarian-matched losses, inference, the lifter."""

from panotaichi.panoptic.head import PanopticHead
from panotaichi.panoptic.inference import panoptic_inference, stuff_id
from panotaichi.panoptic.lifter import LiftStats, PanopticLifter
from panotaichi.panoptic.matching import LossWeights, MatchedLoss, matched_loss

__all__ = [
    "LiftStats",
    "LossWeights",
    "MatchedLoss",
    "PanopticHead",
    "PanopticLifter",
    "matched_loss",
    "panoptic_inference",
    "stuff_id",
]
