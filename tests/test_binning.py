"""Stage 2 (binning) against a plain reference: each tile lists the Gaussians whose tile
rectangle covers it, ordered by (depth, index)."""

import pytest
import torch

from panotaichi import backend
from panotaichi.kernels.autograd import project_and_bin
from panotaichi.kernels.config import KernelConfig
from tests.test_kernels import PATHS, make_scene


def reference_lists(rect, z, tiles_x, n_tiles):
    """Per tile, the ids of the Gaussians whose rectangle covers it, by (depth, id)."""
    lists = [[] for _ in range(n_tiles)]
    for g, (x0, y0, x1, y1) in enumerate(rect.tolist()):
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                lists[ty * tiles_x + tx].append(g)
    return [sorted(ids, key=lambda g: (float(z[g]), g)) for ids in lists]


@pytest.mark.parametrize("gpu", PATHS)
def test_pairs_by_tile_then_depth_then_index(gpu):
    width, height, tile = 45, 37, 8  # 6 x 5 tiles, the last row and column partial
    tensors, K = make_scene(3000, seed=5, z=(-0.5, 4.0), spread=1.5)
    means = tensors[0]
    means[:400, 2] = means[400:800, 2]  # equal depths: the index decides
    means[:1500, :2] = 0.01 * means[:1500, :2]  # crowd the centre tiles (> 1000 Gaussians)
    cfg = KernelConfig(gpu=gpu, tile=tile)
    rad = torch.stack([tensors[2], tensors[5]]).contiguous()
    opa = torch.stack([tensors[3], tensors[6]]).contiguous()
    val = torch.stack([tensors[1], tensors[4]]).contiguous()
    k4 = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    _, rect, tile_start, pairs = backend.launch(project_and_bin, cfg, means.contiguous(), rad, opa,
                                                val, k4, width, height)
    tiles_x, n_tiles = -(-width // tile), -(-width // tile) * -(-height // tile)
    want = reference_lists(rect, means[:, 2], tiles_x, n_tiles)
    assert max(len(w) for w in want) > 1000 and sum(len(w) == 0 for w in want) < n_tiles
    assert tile_start.shape == (n_tiles + 1,) and int(tile_start[-1]) == pairs.shape[0]
    got = [pairs[tile_start[t]:tile_start[t + 1]].tolist() for t in range(n_tiles)]
    assert got == want
