"""The map's way into the splatting kernels: render a MapSnapshot through a camera."""

from __future__ import annotations

import torch

from panotaichi.kernels import render
from panotaichi.kernels.config import TILE
from panotaichi.map.gaussians import MapSnapshot
from panotaichi.types import Intrinsics


def render_snapshot(
    snap: MapSnapshot,
    means_cam: torch.Tensor,
    intr: Intrinsics,
    layers: str = "color",
    tile: int = TILE,
    tiles: torch.Tensor | None = None,
):
    """Render a snapshot whose centres are already in the camera frame: means_cam (N,3); layers,
    tile and tiles as `kernels.render` takes them. Returns its RenderOutput."""
    K = torch.as_tensor(intr.K, dtype=means_cam.dtype, device=means_cam.device)
    return render(
        means_cam,
        snap.colors,
        snap.radius,
        snap.opacity,
        snap.sem,
        snap.sem_radius,
        snap.sem_opacity,
        K,
        intr.width,
        intr.height,
        layers=layers,
        tile=tile,
        tiles=tiles,
    )
