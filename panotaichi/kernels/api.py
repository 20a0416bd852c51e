"""`render`, the kernels' public entry: checks the arguments and picks the compiled config.

Work that a call does not need is compiled out (config.KernelConfig): the layer not rendered,
and (when none of rgb, opacity, sem, sem_opacity requires grad, as in tracking) the appearance
gradients. The differentiable call itself is autograd.py's.
"""

from __future__ import annotations

import torch

from panotaichi import backend
from panotaichi.kernels.autograd import render_fields
from panotaichi.kernels.config import LAYERS, TILE, KernelConfig
from panotaichi.types import RenderOutput

_DTYPES = {torch.float32: "f32", torch.float64: "f64"}


def _check(means_cam, per_gaussian: dict, K, width, height, tile) -> None:
    """ValueError/TypeError naming the argument whose shape or dtype does not fit."""
    if not (isinstance(means_cam, torch.Tensor) and means_cam.dim() == 2 and means_cam.shape[1] == 3):
        got = getattr(means_cam, "shape", means_cam)
        raise ValueError(f"means_cam must be a (N,3) tensor, not {got}")
    if means_cam.dtype not in _DTYPES:
        raise TypeError(f"means_cam must be float32 or float64, not {means_cam.dtype}")
    n = means_cam.shape[0]
    for name, (t, cols, used) in per_gaussian.items():
        if not used:
            continue
        want = (n, cols) if cols else (n,)
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != want:
            raise ValueError(f"{name} must have shape {want}, not {getattr(t, 'shape', t)}")
    # Geometry decides which tiles and pixels get written: a NaN there must not reach the
    # kernels' integer casts (fast math drops NaN checks), so it is refused here. One sum per
    # tensor and one sync: a finite total proves every value finite, and only a non-finite one
    # (an inf or NaN, or an overflow) pays for the exact per-tensor test that names the culprit.
    # So the sums stay in the tensors' own dtype: in float64 they took 4.8 ms at 200k Gaussians
    # (float32: 0.3 ms); isfinite().all() on each was 0.3 ms per render call at 77k.
    geometry = {
        name: per_gaussian[name][0]
        for name in ("radius", "opacity", "sem_radius", "sem_opacity")
        if per_gaussian[name][2]
    }
    geometry["means_cam"] = means_cam
    total = sum(t.detach().sum() for t in geometry.values())
    if not bool(torch.isfinite(total)):
        for name, t in geometry.items():
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} has non-finite values")
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be a (3,3) tensor, not {getattr(K, 'shape', K)}")
    k = K.detach()
    if not bool(torch.isfinite(k).all()) or float(k[0, 0]) <= 0 or float(k[1, 1]) <= 0:
        raise ValueError(f"K must be finite with positive focal lengths, not {k.tolist()}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"image size must be at least 1x1, not {width}x{height}")
    if not 1 <= int(tile) <= 32:  # tile*tile threads form one GPU block (at most 1024)
        raise ValueError(f"tile must be in 1..32, not {tile}")


def render(
    means_cam,
    rgb,
    radius,
    opacity,
    sem,
    sem_radius,
    sem_opacity,
    K,
    width,
    height,
    *,
    layers: str = "both",
    tile: int = TILE,
    pixel_threads: bool | None = None,
    tiles: torch.Tensor | None = None,
) -> RenderOutput:
    """Splat N Gaussians into a width x height image; differentiable in every float input.

    means_cam (N,3) camera-frame centres, OpenCV axes; rgb (N,3); radius (N,); opacity (N,);
    sem (N,3); sem_radius (N,); sem_opacity (N,); K (3,3); activated values, not logits.
    Returns RenderOutput: color (H,W,3), depth (H,W), alpha (H,W), semantic (H,W,3),
    semantic_alpha (H,W). layers="color" renders (and differentiates) only the first three and
    leaves the others None (sem, sem_radius, sem_opacity may then be None); layers="semantic"
    only the last two (rgb, radius, opacity may be None). pixel_threads: the per-pixel (GPU)
    kernels instead of the per-Gaussian CPU ones; default: per-pixel exactly on a GPU backend.
    tiles (ceil(H/tile), ceil(W/tile)) bool: render only these tiles, exactly as a full render
    would; the pixels of the others come out empty (values 0, alpha 0) and take no gradient.
    """
    if layers not in LAYERS:
        raise ValueError(f"layers must be one of {LAYERS}, not {layers!r}")
    color, semantic = layers in ("both", "color"), layers in ("both", "semantic")
    _check(
        means_cam,
        {
            "rgb": (rgb, 3, color),
            "radius": (radius, 0, color),
            "opacity": (opacity, 0, color),
            "sem": (sem, 3, semantic),
            "sem_radius": (sem_radius, 0, semantic),
            "sem_opacity": (sem_opacity, 0, semantic),
        },
        K,
        width,
        height,
        tile,
    )
    if tiles is not None:
        shape = (-(-int(height) // int(tile)), -(-int(width) // int(tile)))
        if not isinstance(tiles, torch.Tensor) or tiles.dtype != torch.bool or tuple(tiles.shape) != shape:
            raise ValueError(f"tiles must be a bool tensor of shape {shape}, not {getattr(tiles, 'shape', tiles)}")
        tiles = tiles.reshape(-1).to(means_cam.device)
    if pixel_threads is None:
        pixel_threads = backend.info().arch != "cpu"
    need_app = any(
        t is not None and t.requires_grad
        for t, on in ((rgb, color), (opacity, color), (sem, semantic), (sem_opacity, semantic))
        if on
    )
    cfg = KernelConfig(
        dtype=_DTYPES[means_cam.dtype],
        gpu=bool(pixel_threads),
        color=color,
        semantic=semantic,
        grad_appearance=need_app,
        tile=int(tile),
    )
    return render_fields(
        cfg, int(width), int(height), tiles, means_cam, rgb, radius, opacity, sem, sem_radius, sem_opacity, K
    )
