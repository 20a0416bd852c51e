"""Differentiable splatting in Taichi: `render(means_cam, rgb, radius, opacity, sem, sem_radius,
sem_opacity, K, width, height, *, layers="both") -> RenderOutput`.

Pipeline (one file per stage): project.py (screen centres, radii, exact culling radii, tile
rectangles) -> binning.py (pairs sorted by tile and depth) -> rasterize.py (forward/backward, a
CPU per-Gaussian path and a GPU per-pixel path) -> autograd.py (the torch.autograd.Function).
reference.py is the dense pure-PyTorch twin the tests check against; config.py holds the pinned
constants and the frozen KernelConfig that keys the compiled kernels.
"""

from panotaichi.kernels.autograd import render
from panotaichi.kernels.reference import render_dense

__all__ = ["render", "render_dense"]
