"""The projection's culling in torch: where on the screen a Gaussian can have an effect.

`screen_footprint` is the centre and the culling radius the projection kernel (project.py) gives
each Gaussian, for code that picks Gaussians by what they can reach on the screen (tracking's
view of the map); a caller that must never drop one the kernels would splat grows the radius
by a pixel, as float rounding here and there may differ. No gradients flow through it.
"""

import torch

from panotaichi.kernels.config import ALPHA_MIN, CULL_PAD, NEAR
from panotaichi.kernels.project import cull_factor


def k4_of(K: torch.Tensor) -> list[float]:
    """(fx, fy, cx, cy) of a (3,3) camera matrix."""
    return [float(x) for x in K.detach().cpu()[[0, 1, 0, 1], [0, 1, 2, 2]]]


def screen_footprint(means_cam, radius, opacity, fx: float, fy: float, cx: float, cy: float):
    """(u, v, reach), each (N,): screen centre and culling radius in pixels of Gaussians at
    means_cam (N,3) with world radius and opacity (N,); reach is 0 where the kernels do not
    render the Gaussian (z <= NEAR, opacity < ALPHA_MIN, radius <= 0)."""
    with torch.no_grad():
        z = means_cam[:, 2]
        front = z > NEAR
        zs = torch.where(front, z, torch.ones_like(z))
        u = fx * means_cam[:, 0] / zs + cx
        v = fy * means_cam[:, 1] / zs + cy
        reach = cull_factor(opacity) * (0.5 * (fx + fy) * radius / zs) + CULL_PAD
        shown = front & (opacity >= ALPHA_MIN) & (radius > 0)
        return u, v, torch.where(shown, reach, torch.zeros_like(reach))
