"""Random and adversarial Gaussian scenes for the kernel tests, and the checks against the dense twin."""

import torch

from panotaichi.kernels import reference, render, render_dense

FIELDS = ("color", "depth", "alpha", "semantic", "semantic_alpha")
NAMES = ("means_cam", "rgb", "radius", "opacity", "sem", "sem_radius", "sem_opacity", "K")  # render's float inputs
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


def one_tile_scene():
    """1500 small, faint Gaussians all inside the first 16x16 tile (of a 20x18 image): long lists, few stops."""
    tensors, _ = make_scene(1500, seed=2, spread=0.2, opacity=(0.02, 0.2), radius=(0.01, 0.05))
    return tensors, torch.tensor([[30.0, 0.0, 7.5], [0.0, 30.0, 7.5], [0.0, 0.0, 1.0]])


def near_plane_scene():
    """Gaussians behind the camera and in front of it, ten of them on and near the near plane close
    to the optical axis, so that the near ones are huge on screen."""
    tensors, K = make_scene(300, seed=3, z=(-1.0, 0.5))
    means = tensors[0]
    means[:10, 2] = torch.tensor([0.0099, 0.0100, 0.0101, 0.0105, 0.011, 0.0, -0.01, 0.02, 0.05, 0.012])
    means[:10, :2] = 0.001
    return tensors, K


def one_pixel_scene():
    """Gaussians around the optical axis of a camera whose principal point is the one pixel of a 1x1 image."""
    tensors, _ = make_scene(200, seed=5, spread=0.05)
    return tensors, torch.tensor([[30.0, 0.0, 0.0], [0.0, 30.0, 0.0], [0.0, 0.0, 1.0]])


def render_and_grads(fn, tensors, K, width, height, seed=0, sparse=0.0, **kw):
    """fn's outputs (`render` or `render_dense`) and the gradients of a random linear function of
    every output w.r.t. every float input (NAMES). With `sparse`, that share of the pixels (drawn
    per output) has zero weight, as a loss on sampled pixels leaves them. The weights are drawn
    on the CPU, so tensors on any device get the same ones."""
    leaves = [t.clone().requires_grad_(True) for t in tensors + [K]]
    out = fn(*leaves[:7], leaves[7], width, height, **kw)
    g, g_mask = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed + 1)
    loss = 0.0
    for o in out:
        if o is None:
            continue
        w = torch.randn(o.shape, generator=g, dtype=torch.float64)
        if sparse:
            keep = torch.rand(o.shape[:2], generator=g_mask, dtype=torch.float64) >= sparse
            w = w * keep.reshape(*o.shape[:2], *[1] * (o.dim() - 2))
        loss = loss + (w.to(device=o.device, dtype=o.dtype) * o).sum()
    loss.backward()
    return out, [t.grad for t in leaves]


def grads(fn, tensors, K, width, height, seed=0, sparse=0.0, **kw):
    """The gradients of `render_and_grads`."""
    return render_and_grads(fn, tensors, K, width, height, seed, sparse, **kw)[1]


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


def half_wall_scene(dtype=torch.float64):
    """Opaque Gaussians over the top rows only, in front of random ones: rows of a tile stop
    while the rest of it stays open, which the CPU kernels skip row by row."""
    back, K = make_scene(200, seed=22, z=(2.0, 3.0), dtype=dtype)
    wall, _ = make_scene(
        160, seed=23, z=(0.5, 0.55), radius=(0.04, 0.06), opacity=(0.97, 0.99), spread=1.2, dtype=dtype
    )
    wall[0][:, 1] = wall[0][:, 2] * (
        -0.45 + 0.2 * torch.rand(160, generator=torch.Generator().manual_seed(24), dtype=dtype)
    )
    return [torch.cat([a, b]) for a, b in zip(back, wall)], K
