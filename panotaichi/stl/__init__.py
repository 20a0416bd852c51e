"""Spatial-Temporal Lifting: a Taichi voxel hash that makes pseudo-labels agree across frames."""

from panotaichi.stl.hashing import EMPTY, KeyTable, VoteTable, majority_vote, voxel_keys
from panotaichi.stl.lifting import LiftResult, SpatialTemporalLifting

__all__ = ["EMPTY", "KeyTable", "LiftResult", "SpatialTemporalLifting", "VoteTable", "majority_vote", "voxel_keys"]
