"""kernels/footprint.py: the torch culling that picks what to hand the kernels never drops a
Gaussian the projection kernel would give one of the chosen tiles."""

import pytest
import torch

from panotaichi import backend
from panotaichi.kernels.config import KernelConfig
from panotaichi.kernels.footprint import k4_of, reaching_tiles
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
def test_reaching_tiles_keeps_every_gaussian_the_kernel_bins_there(scene):
    if scene == "spread":
        tensors, K = make_scene(800, seed=4, spread=1.2)
    else:
        tensors, K = near_plane_scene()
    width, height, tile = 37, 27, 8
    rect = _kernel_rects(tensors, K, width, height, tile)
    layers = [(tensors[2], tensors[3]), (tensors[5], tensors[6])]
    g = torch.Generator().manual_seed(9)
    dropped = 0
    for _ in range(6):
        tiles = torch.rand(4, 5, generator=g) < 0.3
        keep = set(reaching_tiles(tensors[0], layers, k4_of(K), width, height, tile, tiles.reshape(-1)).tolist())
        for i, (tx0, ty0, tx1, ty1) in enumerate(rect.tolist()):
            if bool(tiles[ty0:ty1, tx0:tx1].any()):
                assert i in keep, f"Gaussian {i} has a pair in a chosen tile but was dropped"
        dropped += len(rect) - len(keep)
    assert dropped > 0  # the case exercises the cull
