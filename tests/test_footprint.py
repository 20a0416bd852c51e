"""kernels/footprint.py: the torch footprint, grown by a pixel, covers every tile the projection
kernel bins a Gaussian into, and is never empty for a Gaussian the kernel bins."""

import pytest
import torch

from panotaichi import backend
from panotaichi.kernels.config import KernelConfig
from panotaichi.kernels.footprint import k4_of, screen_footprint
from panotaichi.kernels.jobs import project_and_bin
from tests.helpers.kernel_scenes import make_scene, near_plane_scene


def _kernel_rects(tensors, K, width, height, tile):
    """(N,4) tile rectangles [tx0, ty0, tx1, ty1) the projection kernel gives, both layers."""
    means, rgb, radius, opacity, sem, sem_radius, sem_opacity = tensors
    cfg = KernelConfig(dtype="f64" if means.dtype == torch.float64 else "f32", tile=tile)
    stack = lambda *ts: torch.stack([t.detach() for t in ts]).contiguous()  # noqa: E731
    _, rect, _, _ = backend.launch(
        project_and_bin,
        cfg,
        means.detach().contiguous(),
        stack(radius, sem_radius),
        stack(opacity, sem_opacity),
        stack(rgb, sem),
        k4_of(K),
        width,
        height,
    )
    return rect.long()


@pytest.mark.parametrize("scene", ["spread", "near_plane"])
def test_footprint_covers_every_tile_the_kernel_bins(scene):
    if scene == "spread":
        tensors, K = make_scene(800, seed=4, spread=1.2)
    else:
        tensors, K = near_plane_scene()
    width, height, tile = 37, 27, 8
    rect = _kernel_rects(tensors, K, width, height, tile)
    binned = (rect[:, 2] > rect[:, 0]) & (rect[:, 3] > rect[:, 1])
    reach = None
    for radius, opacity in ((tensors[2], tensors[3]), (tensors[5], tensors[6])):
        u, v, r = screen_footprint(tensors[0], radius, opacity, *k4_of(K))
        reach = r if reach is None else torch.maximum(reach, r)
    grown = reach + 1.0
    for c, size, lo_col in ((u, width, 0), (v, height, 1)):
        n = -(-size // tile)
        lo = torch.floor((c - grown).clamp(-1.0, size) / tile).clamp(0, n - 1).long()
        hi = torch.floor((c + grown).clamp(-1.0, size) / tile).clamp(0, n - 1).long() + 1
        assert (lo[binned] <= rect[binned, lo_col]).all() and (hi[binned] >= rect[binned, lo_col + 2]).all()
    assert (reach[binned] > 0).all()
    assert 0 < int(binned.sum()) < len(rect)  # some Gaussians are culled or off screen
