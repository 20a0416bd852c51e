"""The projection's culling in torch: where on the screen a Gaussian can have an effect.

`screen_footprint` is the centre and the culling radius the projection kernel (project.py) gives
each Gaussian; `reaching_tiles` the Gaussians whose footprint meets a set of tiles. They choose
what to hand the kernels, so they must never drop a Gaussian the kernels would splat: the tile
test grows each footprint by a pixel (float rounding here and there may differ), and a Gaussian
kept in excess only costs its projection. No gradients flow through them.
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


def reaching_tiles(means_cam, layers, k4, width: int, height: int, tile: int, tiles) -> torch.Tensor:
    """(M,) int64, ascending: the Gaussians whose footprint in any layer meets a tile of `tiles`.

    means_cam (N,3); layers [(radius (N,), opacity (N,))] of the layers rendered; k4 (fx, fy,
    cx, cy); tiles (ceil(H/tile) * ceil(W/tile),) bool, row-major. The tiles a footprint covers
    are a rectangle; a summed-area table of `tiles` counts the chosen ones inside it."""
    with torch.no_grad():
        tiles_y, tiles_x = -(-height // tile), -(-width // tile)
        reach = None
        for radius, opacity in layers:
            u, v, r = screen_footprint(means_cam, radius, opacity, *k4)
            reach = r if reach is None else torch.maximum(reach, r)
        grown = reach + 1.0

        def span(c, size, n):  # first and last tile index along one axis, clipped to the image
            lo = torch.floor((c - grown).clamp(-1.0, size) / tile).clamp(0, n - 1).long()
            hi = torch.floor((c + grown).clamp(-1.0, size) / tile).clamp(0, n - 1).long()
            return lo, hi, (c + grown >= 0) & (c - grown <= size - 1)

        x0, x1, in_x = span(u, width, tiles_x)
        y0, y1, in_y = span(v, height, tiles_y)
        table = torch.zeros(tiles_y + 1, tiles_x + 1, dtype=torch.int32, device=means_cam.device)
        table[1:, 1:] = tiles.view(tiles_y, tiles_x).int().cumsum(0).cumsum(1)
        flat, w = table.view(-1), tiles_x + 1
        chosen = flat[(y1 + 1) * w + x1 + 1] - flat[y0 * w + x1 + 1] - flat[(y1 + 1) * w + x0] + flat[y0 * w + x0]
        return ((reach > 0) & in_x & in_y & (chosen > 0)).nonzero()[:, 0]
