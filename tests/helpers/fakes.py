"""Test doubles of the SLAM core and the panoptic lifter with their real method signatures.

They make pipeline tests fast and deterministic: the "tracked" pose is the ground truth moved
by a known function of the frame index, so every run of the same scene gives the same
trajectory whatever the scheduling, and the order of calls can be checked. Nothing here is
used by the package itself.
"""

from __future__ import annotations

import threading
import time
from typing import NamedTuple

import numpy as np
import torch

from panotaichi.map.gaussians import GaussianMap
from panotaichi.types import RenderOutput, Segment


class FakeTrack(NamedTuple):
    pose: np.ndarray
    loss: float
    iterations: int
    seconds: float
    start: str = ""


class FakeMap(NamedTuple):
    is_keyframe: bool
    added: int
    pruned: int
    n_gaussians: int
    loss: float
    iterations: int
    seconds: float
    window: list
    replay: list = []


class FakeLift(NamedTuple):
    loss: float
    iterations: int
    seconds: float


def fake_pose(frame) -> np.ndarray:
    """Ground truth (or identity) shifted by 1 mm per frame along x: a known 'estimate'."""
    pose = np.eye(4) if frame.pose_gt is None else np.array(frame.pose_gt, dtype=np.float64)
    pose[0, 3] += 0.001 * frame.index
    return pose


class _NoKeyframes:
    views: list = []


class FakeCore:
    """SlamCore's interface. `delay` seconds per call makes overlap of threads observable."""

    def __init__(self, cfg, intrinsics, delay: float = 0.0):
        self.cfg, self.K, self.delay = cfg, intrinsics, delay
        self.gmap = GaussianMap(10_000)
        self.keyframes = _NoKeyframes()
        self.calls: list[tuple[str, int, float, float]] = []  # (what, frame index, start, end)
        self._lock = threading.Lock()
        self.tracked: list[int] = []

    def _log(self, what, index, t0):
        with self._lock:
            self.calls.append((what, index, t0, time.perf_counter()))

    def track(self, frame) -> FakeTrack:
        t0 = time.perf_counter()
        time.sleep(self.delay)
        self.tracked.append(frame.index)
        self._log("track", frame.index, t0)
        return FakeTrack(fake_pose(frame), 0.01 * (frame.index + 1), 3, time.perf_counter() - t0)

    def map(self, frame, pose) -> FakeMap:
        t0 = time.perf_counter()
        time.sleep(self.delay)
        with self.gmap.lock:
            pts = torch.tensor(pose[:3, 3], dtype=torch.float32).expand(4, 3) + torch.randn(4, 3) * 0.01
            added = self.gmap.add(pts, torch.full((4, 3), 0.5), torch.full((4,), 0.01), 0.5)
        self._log("map", frame.index, t0)
        key = frame.index % 2 == 0
        return FakeMap(key, added, 0, self.gmap.n, 0.1, 2, time.perf_counter() - t0, [(frame, pose)])

    def render(self, pose, layers="both") -> RenderOutput:
        H, W = self.K.height, self.K.width
        shade = float(abs(pose[0, 3]) % 1.0)
        color = torch.full((H, W, 3), shade)
        depth = torch.full((H, W), 1.5)
        return RenderOutput(color, depth, torch.ones(H, W), torch.zeros(H, W, 3), torch.ones(H, W))

    def state_dict(self) -> dict:
        return {"map": self.gmap.state_dict(), "tracked": list(self.tracked)}

    def load_state_dict(self, d) -> None:
        self.gmap.load_state_dict(d["map"])
        self.tracked = list(d["tracked"])


class FakeLifter:
    """PanopticLifter's interface: two segments (left half class a, right half class b)."""

    def __init__(self, cfg, intrinsics, categories, gmap):
        self.K = intrinsics
        self.cats = sorted(categories)
        self.lifted: list[int] = []
        self.refined: list[str] = []  # the state of the run at each final pass

    def refine(self, keyframes) -> int:
        self.refined.append("after frame %d" % self.lifted[-1] if self.lifted else "before any frame")
        return len(keyframes)

    def lift(self, window, replay=None) -> FakeLift:
        self.lifted.append(window[0][0].index)
        return FakeLift(0.5, 1, 0.0)

    def render_panoptic(self, pose):
        H, W = self.K.height, self.K.width
        ids = np.ones((H, W), np.int32)
        ids[:, W // 2 :] = 2
        return ids, {1: Segment(1, self.cats[0]), 2: Segment(2, self.cats[-1])}

    def state_dict(self) -> dict:
        return {"lifted": list(self.lifted)}

    def load_state_dict(self, d) -> None:
        self.lifted = list(d["lifted"])


def factories(delay: float = 0.0, made: list | None = None):
    """(core_factory, lifter_factory) for pipeline.run; `made` collects the objects built."""
    made = made if made is not None else []

    def core_factory(cfg, intrinsics):
        core = FakeCore(cfg, intrinsics, delay)
        made.append(core)
        return core

    def lifter_factory(cfg, intrinsics, categories, gmap):
        lifter = FakeLifter(cfg, intrinsics, categories, gmap)
        made.append(lifter)
        return lifter, None

    return core_factory, lifter_factory


def tiny_scene(folder, frames: int = 8, size: str = "48x36", seed: int = 0):
    """A small synthetic scene (Replica layout, with panoptic labels) made by the synth room."""
    from panotaichi.config import SynthConfig
    from panotaichi.synth.generate import synth_scene

    return synth_scene(folder, SynthConfig(seed=seed, frames=frames, size=size), progress=False)
