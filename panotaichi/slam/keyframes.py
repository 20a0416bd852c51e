"""Keyframes and the choice of the mapping window by frustum overlap (SplaTAM's rule)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from panotaichi.slam.densify import backproject
from panotaichi.slam.losses import ssim_target
from panotaichi.slam.pose import world_to_camera
from panotaichi.types import Category, Frame, Intrinsics, PanopticLabels, Segment


@dataclass
class View:
    """A frame as mapping uses it: color (H,W,3) float in [0,1], depth (H,W) metres, c2w (4,4)."""

    frame: Frame
    color: torch.Tensor
    depth: torch.Tensor
    c2w: np.ndarray
    _ssim: torch.Tensor | None = dataclasses.field(default=None, repr=False, compare=False)

    def ssim_target(self) -> torch.Tensor:
        """The colour's local moments for losses.ssim, computed once: a keyframe serves many steps."""
        if self._ssim is None:
            self._ssim = ssim_target(self.color)
        return self._ssim


def view_of(frame: Frame, c2w: np.ndarray, device) -> View:
    color = torch.from_numpy(np.ascontiguousarray(frame.color)).to(device, torch.float32) / 255.0
    depth = torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)).to(device)
    return View(frame, color, depth, np.asarray(c2w, dtype=np.float64))


def sample_points(view: View, intr: Intrinsics, count: int, generator: torch.Generator) -> torch.Tensor:
    """Up to `count` random back-projected points (M,3) of the view's valid depth, world frame."""
    valid = view.depth > 0
    idx = torch.nonzero(valid.flatten())[:, 0]
    if idx.numel() > count:
        idx = idx[torch.randperm(idx.numel(), generator=generator)[:count].to(idx.device)]
    mask = torch.zeros(valid.numel(), dtype=torch.bool, device=valid.device)
    mask[idx] = True
    pts = backproject(view.depth, intr, mask.view_as(valid))
    T = torch.as_tensor(view.c2w, dtype=torch.float32, device=pts.device)
    return pts @ T[:3, :3].T + T[:3, 3]


def overlap(points: torch.Tensor, c2w: np.ndarray, intr: Intrinsics) -> float:
    """Share of world points (M,3) in front of the camera c2w and inside its image."""
    if points.shape[0] == 0:
        return 0.0
    p = world_to_camera(points, c2w)
    z = p[:, 2]
    zs = z.clamp(min=1e-6)
    u = p[:, 0] / zs * intr.fx + intr.cx
    v = p[:, 1] / zs * intr.fy + intr.cy
    inside = (z > 0) & (u > -0.5) & (u < intr.width - 0.5) & (v > -0.5) & (v < intr.height - 0.5)
    return float(inside.float().mean())


class Keyframes:
    """The keyframes so far, and the window of those that overlap a new frame most."""

    def __init__(self, intrinsics: Intrinsics, samples: int = 1600, seed: int = 0):
        self.intrinsics = intrinsics
        self.samples = samples
        self.views: list[View] = []
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.views)

    def add(self, view: View) -> None:
        self.views.append(view)

    def ranked(self, current: View) -> list[tuple[float, View]]:
        """(overlap, keyframe) for every keyframe with overlap > 0, most overlapping first."""
        pts = sample_points(current, self.intrinsics, self.samples, self.generator)
        scored = [(overlap(pts, kf.c2w, self.intrinsics), kf) for kf in self.views]
        return sorted((s for s in scored if s[0] > 0), key=lambda s: -s[0])

    def window(self, current: View, size: int) -> list[View]:
        """The current view, the last keyframe and the `size - 2` keyframes overlapping it most."""
        chosen = [kf for _, kf in self.ranked(current)[: max(size - 2, 0)]]
        if self.views and all(kf is not self.views[-1] for kf in chosen) and size >= 2:
            chosen.append(self.views[-1])
        return [current] + chosen[: max(size - 1, 0)]


def _labels_state(labels: PanopticLabels | None):
    if labels is None:
        return None
    return {
        "ids": torch.from_numpy(labels.ids.copy()),
        "segments": [(s.id, s.category_id, s.iscrowd, s.score) for s in labels.segments.values()],
        "categories": [(c.id, c.name, c.isthing, tuple(c.color)) for c in labels.categories.values()],
    }


def _labels_from_state(d) -> PanopticLabels | None:
    if d is None:
        return None
    return PanopticLabels(
        ids=d["ids"].numpy(),
        segments={s[0]: Segment(*s) for s in d["segments"]},
        categories={c[0]: Category(*c) for c in d["categories"]},
    )


def view_state(view: View) -> dict:
    """A View as tensors and plain values (for torch.save, also with weights_only loading)."""
    f = view.frame
    return {
        "index": f.index,
        "frame_id": f.frame_id,
        "timestamp": f.timestamp,
        "name": f.name,
        "color": torch.from_numpy(np.ascontiguousarray(f.color)),
        "depth": torch.from_numpy(f.depth.copy()),
        "intrinsics": dataclasses.astuple(f.intrinsics),
        "pose_gt": None if f.pose_gt is None else torch.from_numpy(np.asarray(f.pose_gt, np.float64)),
        "pseudo_labels": _labels_state(f.pseudo_labels),
        "gt_labels": _labels_state(f.gt_labels),
        "c2w": torch.from_numpy(view.c2w.copy()),
    }


def view_from_state(d: dict, device) -> View:
    frame = Frame(
        index=d["index"],
        frame_id=d["frame_id"],
        timestamp=d["timestamp"],
        name=d["name"],
        color=d["color"].numpy(),
        depth=d["depth"].numpy(),
        intrinsics=Intrinsics(*d["intrinsics"]),
        pose_gt=None if d["pose_gt"] is None else d["pose_gt"].numpy(),
        pseudo_labels=_labels_from_state(d["pseudo_labels"]),
        gt_labels=_labels_from_state(d["gt_labels"]),
    )
    return view_of(frame, d["c2w"].numpy(), device)
