"""Random and adversarial Gaussian scenes for the kernel tests, and the checks against the dense twin."""

import torch

from panotaichi.kernels import reference, render, render_dense

FIELDS = ("color", "depth", "alpha", "semantic", "semantic_alpha")
PATHS = [False, True]  # the CPU per-Gaussian kernels, the GPU per-pixel kernels (on the CPU)


def make_scene(n, seed=0, dtype=torch.float32, z=(0.3, 4.0), spread=1.0, radius=(0.02, 0.12), opacity=(0.05, 1.0)):
    """Random Gaussians in front of a 30 px focal camera; returns the 7 tensors and K."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    zs = rnd(n, lo=z[0], hi=z[1])
    means = torch.stack([rnd(n, lo=-spread, hi=spread) * zs, rnd(n, lo=-spread, hi=spread) * zs, zs], 1)
    t = [
        means,
        rnd(n, 3),
        rnd(n, lo=radius[0], hi=radius[1]),
        rnd(n, lo=opacity[0], hi=opacity[1]),
        rnd(n, 3),
        rnd(n, lo=radius[0], hi=radius[1]),
        rnd(n, lo=opacity[0], hi=opacity[1]),
    ]
    K = torch.tensor([[30.0, 0.0, 17.3], [0.0, 28.0, 12.6], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return [x.to(dtype) for x in t], K.to(dtype)


def assert_forward_matches(tensors, K, width, height, pixel_threads, tol=1e-4):
    out = render(*tensors, K, width, height, pixel_threads=pixel_threads)
    ref = render_dense(*tensors, K, width, height)
    for name, a, b in zip(FIELDS, out, ref):
        assert a.shape == b.shape, name
        assert a.dtype == tensors[0].dtype, name
        err = float((a - b).abs().max()) if a.numel() else 0.0
        assert err < tol, f"{name}: max abs error {err}"
    return out, ref


def assert_stopping_fires(tensors, K, width, height, monkeypatch):
    """The twin without the stopping rule differs visibly in both layers: the rule fires."""
    ref = render_dense(*tensors, K, width, height)
    with monkeypatch.context() as mp:
        mp.setattr(reference, "T_MIN", 0.0)
        no_stop = render_dense(*tensors, K, width, height)
    assert float((no_stop.color - ref.color).abs().max()) > 1e-4
    assert float((no_stop.semantic - ref.semantic).abs().max()) > 1e-4


def opaque_wall_scene(dtype=torch.float32):
    """Large opaque Gaussians in front of random ones: every pixel stops, whole tiles finish
    early, and the Gaussians behind must not contribute (or receive gradients)."""
    back, K = make_scene(200, seed=20, z=(2.0, 3.0), dtype=dtype)
    wall, _ = make_scene(120, seed=21, z=(0.5, 0.6), radius=(0.2, 0.3), opacity=(0.95, 0.99), spread=0.7, dtype=dtype)
    return [torch.cat([a, b]) for a, b in zip(back, wall)], K
