"""The Gaussian map: 13 values per Gaussian, capacity-doubling growth, pruning, PLY in/out."""

from panotaichi.map.gaussians import FIELDS, GaussianMap, MapFullError, MapSnapshot
from panotaichi.map.ply import load_ply, save_ply

__all__ = ["FIELDS", "GaussianMap", "MapFullError", "MapSnapshot", "load_ply", "save_ply"]
