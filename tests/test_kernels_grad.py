"""Backward of the Taichi splatting kernels: gradcheck and the dense twin's autograd."""

import pytest
import torch

from panotaichi.kernels import render, render_dense
from panotaichi.kernels.config import LANES, RECUR_MIN_R, KernelConfig
from panotaichi.kernels.raster_common import band_rows
from tests.helpers.kernel_scenes import (
    NAMES,
    PATHS,
    assert_forward_matches,
    assert_stopping_fires,
    grads,
    half_wall_scene,
    make_scene,
    opaque_wall_scene,
)


def assert_grads_match(tensors, K, width, height, pixel_threads, tol=1e-3, sparse=0.0):
    got = grads(render, tensors, K, width, height, sparse=sparse, pixel_threads=pixel_threads)
    ref = grads(render_dense, tensors, K, width, height, sparse=sparse)
    for name, a, b in zip(NAMES, got, ref):
        assert a is not None and a.shape == b.shape, name
        assert float(b.norm()) > 0, f"{name}: the case exercises no gradient"
        rel = float((a - b).norm() / b.norm())
        assert rel < tol, f"{name}: relative error {rel}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("pixel_threads", PATHS)
def test_grads_match_twin(pixel_threads, dtype):
    tensors, K = make_scene(400, seed=11, dtype=dtype)
    assert_grads_match(tensors, K, 37, 27, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
@pytest.mark.parametrize("sparse", [0.9, 0.99])
def test_grads_match_twin_with_most_pixels_without_gradient(pixel_threads, sparse):
    """Pixels whose output grads are all zero are skipped by the backward; the rest must still add up."""
    tensors, K = make_scene(400, seed=14, dtype=torch.float64)
    assert_grads_match(tensors, K, 37, 27, pixel_threads, sparse=sparse)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_grads_match_twin_early_termination(pixel_threads, monkeypatch):
    tensors, K = make_scene(150, seed=12, radius=(0.2, 0.6), opacity=(0.6, 1.0), spread=0.4, dtype=torch.float64)
    assert_stopping_fires(tensors, K, 29, 23, monkeypatch)
    assert_grads_match(tensors, K, 29, 23, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_grads_match_twin_opaque_wall(pixel_threads):
    tensors, K = opaque_wall_scene(torch.float64)
    assert_grads_match(tensors, K, 36, 26, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_grads_match_twin_rows_that_stop(pixel_threads):
    tensors, K = half_wall_scene(torch.float64)
    assert_grads_match(tensors, K, 36, 26, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_grads_near_plane_and_off_screen(pixel_threads):
    tensors, K = make_scene(300, seed=13, z=(-0.5, 2.0), spread=2.0, dtype=torch.float64)
    assert_grads_match(tensors, K, 33, 25, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_grads_without_gaussians(pixel_threads):
    for n in (0, 5):  # none at all, and five that are all culled (behind the camera)
        tensors, K = make_scene(n, seed=19, z=(-2.0, -0.5))
        got = grads(render, tensors, K, 10, 6, pixel_threads=pixel_threads)
        for name, t, g in zip(NAMES, tensors + [K], got):
            assert g is not None and g.shape == t.shape and float(g.abs().sum()) == 0.0, name


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_gradcheck_float64(pixel_threads):
    # Opacities below 0.99/1.0 keep alpha off its clamp; radii large enough to span pixels.
    tensors, K = make_scene(10, seed=14, dtype=torch.float64, radius=(0.1, 0.3), opacity=(0.3, 0.9), spread=0.3)
    K = torch.tensor([[12.0, 0.0, 4.2], [0.0, 11.0, 3.1], [0.0, 0.0, 1.0]], dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in tensors + [K]]

    def fn(*a):
        return tuple(render(*a[:7], a[7], 9, 7, pixel_threads=pixel_threads))

    assert torch.autograd.gradcheck(fn, tuple(leaves), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_gradcheck_float64_early_termination(pixel_threads, monkeypatch):
    tensors, K = make_scene(8, seed=15, dtype=torch.float64, radius=(0.4, 0.7), opacity=(0.9, 0.97), spread=0.2)
    K = torch.tensor([[12.0, 0.0, 4.2], [0.0, 11.0, 3.1], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert_stopping_fires(tensors, K, 9, 7, monkeypatch)
    leaves = [t.clone().requires_grad_(True) for t in tensors]

    def fn(*a):
        return tuple(render(*a, K, 9, 7, pixel_threads=pixel_threads))

    assert torch.autograd.gradcheck(fn, tuple(leaves), eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("layers", ["color", "semantic"])
@pytest.mark.parametrize("pixel_threads", PATHS)
def test_layer_grads_equal_both(pixel_threads, layers):
    tensors, K = make_scene(300, seed=16, dtype=torch.float64)
    full = grads(render, tensors, K, 30, 20, pixel_threads=pixel_threads)
    only = [t.clone().requires_grad_(True) for t in tensors]
    out = render(*only, K, 30, 20, layers=layers, pixel_threads=pixel_threads)
    # The same random weights as `grads`, for the fields this layer renders.
    g = torch.Generator().manual_seed(0)
    ws = [torch.randn(o.shape, generator=g, dtype=torch.float64) for o in render(*tensors, K, 30, 20)]
    loss = sum((w * o).sum() for w, o in zip(ws, out) if o is not None)
    loss.backward()
    idx = [1, 2, 3] if layers == "color" else [4, 5, 6]
    for i in idx:
        assert torch.allclose(only[i].grad, full[i], rtol=1e-10, atol=1e-12), NAMES[i]
    other = [4, 5, 6] if layers == "color" else [1, 2, 3]
    assert all(only[i].grad is None or float(only[i].grad.abs().max()) == 0 for i in other)


@pytest.mark.parametrize("layers", ["color", "both", "semantic"])
@pytest.mark.parametrize("pixel_threads", PATHS)
def test_means_only_gradient_path(pixel_threads, layers):
    # Tracking differentiates through means_cam only: the kernels compile the appearance
    # gradients (and their atomic adds) out; the means gradient must still be the twin's.
    tensors, K = make_scene(300, seed=17)

    def means_grad(fn, **kw):
        means = tensors[0].clone().requires_grad_(True)
        out = fn(means, *tensors[1:], K, 30, 20, layers=layers, **kw)
        g = torch.Generator().manual_seed(0)
        loss = sum(
            (torch.randn(o.shape, generator=g, dtype=torch.float64).to(o.dtype) * o).sum() for o in out if o is not None
        )
        loss.backward()
        return means.grad

    got, ref = means_grad(render, pixel_threads=pixel_threads), means_grad(render_dense)
    assert float(ref.norm()) > 0 and float((got - ref).norm() / ref.norm()) < 1e-3


@pytest.mark.parametrize("width,height,rows", [(30, 20, 1), (64, 32, 2), (150, 90, 8), (200, 130, 16)])
def test_cpu_row_bands_forward_and_grads_match_twin(width, height, rows):
    """The CPU path splits tiles into row bands until there are MIN_CPU_TASKS tasks: one-row
    bands on tiny images, wider ones on larger, whole tiles from 64 tiles on. All must agree
    with the twin, forward and backward (Gaussians crossing band edges included)."""
    n_tiles = -(-width // 16) * -(-height // 16)
    assert band_rows(KernelConfig(), n_tiles) == rows  # the case exercises the band size it names
    tensors, K = make_scene(300, seed=23, dtype=torch.float64, radius=(0.05, 0.3))
    K = K.clone()
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 3.0 * width, 3.0 * width, width / 2, height / 2
    assert_forward_matches(tensors, K, width, height, False, tol=1e-9)
    assert_grads_match(tensors, K, width, height, False)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_tile_subset_equals_the_full_render_on_its_tiles(pixel_threads):
    """`tiles`: the kept tiles render and differentiate exactly as in the full render, the others
    stay empty; a loss on the kept tiles' pixels gets the full render's gradients."""
    tensors, K = make_scene(500, seed=21, dtype=torch.float64)
    width, height, tile = 37, 27, 8
    tiles = torch.rand(4, 5, generator=torch.Generator().manual_seed(3)) < 0.4
    assert 0 < int(tiles.sum()) < tiles.numel()
    inside = tiles.repeat_interleave(tile, 0).repeat_interleave(tile, 1)[:height, :width]

    def run(**kw):
        leaves = [t.clone().requires_grad_(True) for t in tensors + [K]]
        out = render(*leaves[:7], leaves[7], width, height, tile=tile, pixel_threads=pixel_threads, **kw)
        g = torch.Generator().manual_seed(5)
        loss = sum(
            (
                torch.randn(o.shape, generator=g, dtype=torch.float64)
                * inside.reshape(height, width, *[1] * (o.dim() - 2))
                * o
            ).sum()
            for o in out
        )
        loss.backward()
        return out, [t.grad for t in leaves]

    (full, g_full), (part, g_part) = run(), run(tiles=tiles)
    for name, a, b in zip(("color", "depth", "alpha", "semantic", "semantic_alpha"), part, full):
        assert torch.equal(a[inside], b[inside].detach()), name
        assert float(a[~inside].detach().abs().max()) == 0.0, name
        assert float(b[~inside].detach().abs().max()) > 0.0, (
            f"{name}: the dropped tiles are not empty in the full render"
        )
    for name, a, b in zip(NAMES, g_part, g_full):
        assert float(b.norm()) > 0, name
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12), name


def test_tile_subset_shape_is_checked():
    tensors, K = make_scene(10, seed=1)
    with pytest.raises(ValueError, match="tiles must be a bool tensor of shape"):
        render(*tensors, K, 37, 27, tile=8, tiles=torch.ones(3, 5, dtype=torch.bool))


def test_cpu_lane_windows_wide_boxes_and_sub_pixel_gaussians_match_twin():
    """The CPU kernels do a box row LANES columns at a time: boxes several windows wide, boxes
    that end inside a window, and sub-pixel Gaussians (the direct exponential) in one scene, the
    forward and every gradient against the twin."""
    tensors, K = make_scene(500, seed=5, z=(0.25, 5.0), radius=(0.01, 0.15))
    m, r = tensors[0], tensors[2]
    r2d = float(K[0, 0]) * r / m[:, 2]  # screen radius, pixels
    assert int((2 * 3 * r2d > 3 * LANES).sum()) >= 10  # boxes over three windows wide
    assert int((r2d < RECUR_MIN_R).sum()) >= 10
    assert_forward_matches(tensors, K, 45, 35, pixel_threads=False)
    assert_grads_match(tensors, K, 45, 35, pixel_threads=False)
