"""Forward of the Taichi splatting kernels against the dense PyTorch twin ."""

import threading

import pytest
import torch

from panotaichi import backend
from panotaichi.kernels import render, render_dense
from panotaichi.kernels.jobs import forward_job
from panotaichi.kernels.config import NOT_STOPPED, KernelConfig
from tests.helpers.kernel_scenes import (
    FIELDS,
    PATHS,
    assert_forward_matches,
    assert_stopping_fires,
    half_wall_scene,
    make_scene,
    near_plane_scene,
    one_pixel_scene,
    one_tile_scene,
    opaque_wall_scene,
)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_random_scene_odd_size(pixel_threads):
    tensors, K = make_scene(600, seed=1)
    out, _ = assert_forward_matches(tensors, K, 37, 27, pixel_threads)  # not tile multiples
    assert float(out.alpha.max()) > 0.5 and float(out.semantic_alpha.max()) > 0.5


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_over_a_thousand_gaussians_in_one_tile(pixel_threads):
    tensors, K = one_tile_scene()
    m = tensors[0]
    u, v = 30.0 * m[:, 0] / m[:, 2] + 7.5, 30.0 * m[:, 1] / m[:, 2] + 7.5
    assert int(((u >= 0) & (u < 16) & (v >= 0) & (v < 16)).sum()) == 1500
    assert_forward_matches(tensors, K, 20, 18, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_behind_camera_and_near_plane(pixel_threads):
    tensors, K = near_plane_scene()
    out, _ = assert_forward_matches(tensors, K, 33, 25, pixel_threads)
    assert float(out.alpha.max()) > 0.5


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_off_screen(pixel_threads):
    tensors, K = make_scene(400, seed=4, spread=3.0)  # most project outside the image
    assert_forward_matches(tensors, K, 35, 26, pixel_threads)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_zero_gaussians(pixel_threads):
    tensors, K = make_scene(0)
    out, _ = assert_forward_matches(tensors, K, 19, 7, pixel_threads)
    assert all(float(o.abs().max()) == 0.0 for o in out)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_all_culled(pixel_threads):
    tensors, K = make_scene(50, seed=18, z=(-2.0, 0.01))  # behind or on the near plane
    out, _ = assert_forward_matches(tensors, K, 12, 9, pixel_threads)
    assert float(out.alpha.abs().max()) == 0.0


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_one_by_one_image(pixel_threads):
    tensors, K = one_pixel_scene()
    out, _ = assert_forward_matches(tensors, K, 1, 1, pixel_threads)
    assert float(out.alpha) > 0.0


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_early_termination(pixel_threads, monkeypatch):
    # Large, nearly opaque Gaussians: T falls below 1e-4 after a few of them in most pixels.
    tensors, K = make_scene(200, seed=6, radius=(0.3, 0.8), opacity=(0.9, 1.0), spread=0.4)
    assert_forward_matches(tensors, K, 29, 23, pixel_threads)
    assert_stopping_fires(tensors, K, 29, 23, monkeypatch)


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_opaque_wall(pixel_threads):
    tensors, K = opaque_wall_scene()
    assert_forward_matches(tensors, K, 36, 26, pixel_threads)
    cfg = KernelConfig(gpu=pixel_threads)
    means, rgb, radius, opacity, sem, sem_radius, sem_opacity = tensors
    k4 = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    state, _ = backend.launch(
        forward_job,
        cfg,
        means,
        torch.stack([radius, sem_radius]),
        torch.stack([opacity, sem_opacity]),
        torch.stack([rgb, sem]),
        k4,
        36,
        26,
    )
    assert bool((state[..., 6] < NOT_STOPPED).all())  # every pixel of both layers stopped


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_rows_that_stop_in_an_open_tile(pixel_threads):
    """Whole rows of the first tile row stop behind an opaque strip while the rows below stay
    open: the CPU kernels skip the stopped rows and must still match the twin."""
    tensors, K = half_wall_scene(torch.float32)
    assert_forward_matches(tensors, K, 36, 26, pixel_threads)
    means, rgb, radius, opacity, sem, sem_radius, sem_opacity = tensors
    k4 = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    stacked = (torch.stack([radius, sem_radius]), torch.stack([opacity, sem_opacity]), torch.stack([rgb, sem]))
    state, _ = backend.launch(forward_job, KernelConfig(gpu=pixel_threads), means, *stacked, k4, 36, 26)
    stopped = state[0, ..., 6] < NOT_STOPPED
    assert bool(stopped[1:6].all()) and not bool(stopped[8:16].any())


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_float64(pixel_threads):
    tensors, K = make_scene(300, seed=7, dtype=torch.float64)
    assert_forward_matches(tensors, K, 21, 17, pixel_threads, tol=1e-10)


@pytest.mark.parametrize("tile", [8, 13])
def test_other_tile_sizes(tile):
    tensors, K = make_scene(300, seed=8)
    out = render(*tensors, K, 37, 27, tile=tile)
    ref = render_dense(*tensors, K, 37, 27)
    for name, a, b in zip(FIELDS, out, ref):
        assert float((a - b).abs().max()) < 1e-4, name


@pytest.mark.parametrize("pixel_threads", PATHS)
def test_layers_equal_both(pixel_threads):
    tensors, K = make_scene(300, seed=9)
    both = render(*tensors, K, 30, 20, pixel_threads=pixel_threads)
    col = render(*tensors[:4], None, None, None, K, 30, 20, layers="color", pixel_threads=pixel_threads)
    sem = render(tensors[0], None, None, None, *tensors[4:], K, 30, 20, layers="semantic", pixel_threads=pixel_threads)
    assert col.semantic is None and col.semantic_alpha is None
    assert sem.color is None and sem.depth is None and sem.alpha is None
    for name in FIELDS[:3]:
        assert torch.equal(getattr(col, name), getattr(both, name)), name
    for name in FIELDS[3:]:
        assert torch.equal(getattr(sem, name), getattr(both, name)), name


def test_render_from_another_thread():
    tensors, K = make_scene(100, seed=10)
    result = {}

    def work():
        result["out"] = render(*tensors, K, 16, 12)

    th = threading.Thread(target=work)
    th.start()
    th.join()
    ref = render_dense(*tensors, K, 16, 12)
    assert float((result["out"].color - ref.color).abs().max()) < 1e-4


def test_bad_inputs():
    tensors, K = make_scene(10)
    with pytest.raises(ValueError, match="radius"):
        render(tensors[0], tensors[1], tensors[2][:5], *tensors[3:], K, 8, 8)
    with pytest.raises(ValueError, match="layers"):
        render(*tensors, K, 8, 8, layers="depth")
    with pytest.raises(ValueError, match="image size"):
        render(*tensors, K, 0, 8)
    bad = tensors[0].clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="means_cam has non-finite"):
        render(bad, *tensors[1:], K, 8, 8)
    t = [x.clone() for x in tensors]
    t[6][2] = float("inf")
    with pytest.raises(ValueError, match="sem_opacity has non-finite"):
        render(*t, K, 8, 8)
    t = [x.clone() for x in tensors]
    t[2][0], t[2][1] = float("inf"), -float("inf")  # they sum to NaN, not to a finite total
    with pytest.raises(ValueError, match="^radius has non-finite"):
        render(*t, K, 8, 8)
    t = [x.double() for x in tensors]
    t[0][:2, 2] = 1e308  # finite values whose sum overflows: not refused
    render(*t, K.double(), 8, 8)
    t = [x.clone() for x in tensors]
    t[0][:2, 2] = 3e38  # the same in float32, which the sums are in
    render(*t, K, 8, 8)
    with pytest.raises(TypeError, match="float32 or float64"):
        render(tensors[0].half(), *tensors[1:], K, 8, 8)
