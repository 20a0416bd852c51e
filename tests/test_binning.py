"""Stage 2 (binning) against a plain reference: each tile lists the Gaussians whose tile
rectangle covers it, ordered by (depth, index)."""

import pytest
import torch

from panotaichi import backend
from panotaichi.kernels.jobs import keep_tiles, project_and_bin
from panotaichi.kernels.config import KernelConfig
from panotaichi.kernels.tile_sort import DIGIT, SMALL
from tests.helpers.kernel_scenes import PATHS, make_scene


def reference_lists(rect, z, tiles_x, n_tiles):
    """Per tile, the ids of the Gaussians whose rectangle covers it, by (depth, id)."""
    lists = [[] for _ in range(n_tiles)]
    for g, (x0, y0, x1, y1) in enumerate(rect.tolist()):
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                lists[ty * tiles_x + tx].append(g)
    return [sorted(ids, key=lambda g: (float(z[g]), g)) for ids in lists]


def bin_scene(tensors, K, width, height, tile, gpu):
    """(rect, tile_start, pairs, tiles_x, n_tiles) of project_and_bin on a scene."""
    means = tensors[0]
    cfg = KernelConfig(gpu=gpu, tile=tile, dtype="f32" if means.dtype == torch.float32 else "f64")
    rad = torch.stack([tensors[2], tensors[5]]).contiguous()
    opa = torch.stack([tensors[3], tensors[6]]).contiguous()
    val = torch.stack([tensors[1], tensors[4]]).contiguous()
    k4 = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    _, rect, tile_start, pairs = backend.launch(
        project_and_bin, cfg, means.contiguous(), rad, opa, val, k4, width, height
    )
    tiles_x, n_tiles = -(-width // tile), -(-width // tile) * -(-height // tile)
    return rect, tile_start, pairs, tiles_x, n_tiles


def assert_binned(tensors, K, width, height, tile, gpu):
    """The pairs equal the reference lists; returns those lists."""
    rect, tile_start, pairs, tiles_x, n_tiles = bin_scene(tensors, K, width, height, tile, gpu)
    want = reference_lists(rect, tensors[0][:, 2], tiles_x, n_tiles)
    assert tile_start.shape == (n_tiles + 1,) and int(tile_start[-1]) == pairs.shape[0]
    got = [pairs[tile_start[t] : tile_start[t + 1]].tolist() for t in range(n_tiles)]
    assert got == want
    return want


@pytest.mark.parametrize("gpu", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pairs_by_tile_then_depth_then_index(gpu, dtype):
    width, height, tile = 45, 37, 8  # 6 x 5 tiles, the last row and column partial
    tensors, K = make_scene(3000, seed=5, z=(-0.5, 4.0), spread=1.5, dtype=dtype)
    means = tensors[0]
    means[:400, 2] = means[400:800, 2]  # equal depths: the index decides
    means[:1500, :2] = 0.01 * means[:1500, :2]  # crowd the centre tiles (> 1000 Gaussians)
    want = assert_binned(tensors, K, width, height, tile, gpu)
    assert max(len(w) for w in want) > 1000 and sum(len(w) == 0 for w in want) < len(want)


def clustered_tile_scene(dtype):
    """One tile (tile 8, the one holding K's principal point) with a dense cluster of depths
    beside a few far Gaussians, and exact ties; the rest of the image random."""
    tensors, K = make_scene(900, seed=9, dtype=dtype, radius=(0.02, 0.05))
    means = tensors[0]
    g = torch.Generator().manual_seed(3)
    means[:600, :2] = 0.001 * means[:600, :2]
    means[:600, 2] = 2.0 + 1e-5 * torch.rand(600, generator=g, dtype=torch.float64).to(dtype)
    means[100:200, 2] = means[100, 2]  # a hundred exact ties inside the cluster
    means[600:603, :2] = 0.0
    means[600:603, 2] = torch.tensor([30.0, 40.0, 60.0], dtype=dtype)
    tensors[2][600:603] = tensors[5][600:603] = 2.0  # large enough to reach the screen there
    return tensors, K


@pytest.mark.parametrize("gpu", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_clustered_depths_in_one_tile(gpu, dtype):
    tensors, K = clustered_tile_scene(dtype)
    want = assert_binned(tensors, K, 40, 30, 8, gpu)
    # The scene stresses the CPU sort's crowded-bucket path: in the crowded tile, the top
    # DIGIT bits of the key span put more than SMALL pairs into one bucket.
    crowded = max(want, key=len)
    z = tensors[0][:, 2]
    keys = z.view(torch.int32 if dtype == torch.float32 else torch.int64)[crowded].long()
    span = int(keys.max() - keys.min())
    assert 600 in crowded and 602 in crowded
    assert any(0 < len(w) <= SMALL for w in want)  # and tiles short enough for insertion sort
    buckets = (keys - keys.min()) >> max(span.bit_length() - DIGIT, 0)
    assert int(torch.bincount(buckets).max()) > SMALL


@pytest.mark.parametrize("gpu", PATHS)
def test_one_depth_for_a_whole_tile(gpu):
    tensors, K = make_scene(400, seed=11)
    tensors[0][:, :2] = 0.001 * tensors[0][:, :2]
    tensors[0][:, 2] = 1.5  # every key equal: the order is the index order
    want = assert_binned(tensors, K, 30, 20, 8, gpu)
    assert max(want, key=len) == list(range(400))


def test_keep_tiles_against_a_loop_over_the_tiles():
    g = torch.Generator().manual_seed(4)
    counts = torch.randint(0, 6, (23,), generator=g, dtype=torch.int32)
    counts[[0, 7, 22]] = 0  # empty tiles, first and last among them
    tile_start = torch.zeros(24, dtype=torch.int32)
    tile_start[1:] = counts.cumsum(0)
    pairs = torch.randint(0, 1000, (int(tile_start[-1]),), generator=g, dtype=torch.int32)
    some = torch.rand(23, generator=g) < 0.4
    for tiles in (some, torch.zeros(23, dtype=torch.bool), torch.ones(23, dtype=torch.bool)):
        start, kept = keep_tiles(tile_start, pairs, tiles)
        lists = [pairs[tile_start[t] : tile_start[t + 1]] if tiles[t] else pairs[:0] for t in range(23)]
        assert torch.equal(kept, torch.cat(lists))
        assert torch.equal(start[1:] - start[:-1], torch.tensor([len(x) for x in lists], dtype=torch.int32))
        assert int(start[0]) == 0 and start.dtype == tile_start.dtype
