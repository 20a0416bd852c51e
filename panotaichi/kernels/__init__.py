"""Differentiable splatting: `render(means_cam, rgb, radius, opacity, sem, sem_radius,
sem_opacity, K, width, height) -> RenderOutput`.

For now `render` is the dense pure-PyTorch twin (reference.py): exact and differentiable, but
O(H*W*N) in memory, so only for small images. It is replaced by the Taichi tile pipeline as soon
as that passes its tests; the signature and outputs stay the same.
"""

from panotaichi.kernels.reference import render_dense

render = render_dense

__all__ = ["render", "render_dense"]
