"""Differentiable splatting in Taichi: `render(means_cam, rgb, radius, opacity, sem, sem_radius,
sem_opacity, K, width, height, *, layers="both") -> RenderOutput`.

A stage per file; each kernel comes from a cached factory keyed by what it specialises on:
  transform.py        0  world centres into the camera frame (`rigid`, differentiable in the pose)
  project.py          1  screen centres, radii, exact culling radii, tile rectangles
                         (footprint.py: the same culling in torch, for tracking's view
                         of the map)
  binning.py          2  Gaussian-tile pairs sorted by tile and depth (+ tile_sort.py, CPU)
  raster_forward.py   3  composite each tile's list front to back into per-pixel state
  raster_backward.py  3  walk it back to front into screen-space gradients
  raster_common.py       what both rasterizers share: task layout, the separable box
The glue: jobs.py chains the stages on the Taichi owner thread, autograd.py is the
torch.autograd.Function around those jobs, api.py `render` (argument checks, config choice).
reference.py is the dense pure-PyTorch twin the tests check against; config.py holds the pinned
constants, the record layouts and the frozen KernelConfig; tasks.py spreads CPU tasks over threads.
"""

from panotaichi.kernels.api import render
from panotaichi.kernels.reference import render_dense

__all__ = ["render", "render_dense"]
