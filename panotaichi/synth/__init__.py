"""Synthetic data: procedural rooms with panoptic ground truth, the 2D label-noise model, and
rendering of coloured meshes along a trajectory (Open3D RaycastingScene), all written in the
Replica layout of FORMATS.md."""

from panotaichi.synth.categories import CATEGORIES, CATEGORY_BY_NAME, CATEGORY_DICT, CONFUSABLE

__all__ = ["CATEGORIES", "CATEGORY_BY_NAME", "CATEGORY_DICT", "CONFUSABLE"]
