"""SlamCore: per-frame tracking and mapping on one Gaussian map, as the pipeline stages call them.

Thread model: `track(frame t+1)` may run in one thread while `map(frame t, pose)` runs in another.
`track` renders a snapshot of the map (detached copies) that `map` replaces at its end under
`gmap.lock`; `map` holds the lock for its whole duration, so anything else that mutates the map
(the lifting stage's semantic optimisation) takes the lock too and never sees half a step.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import torch

from panotaichi import backend
from panotaichi.config import Config
from panotaichi.errors import InputError
from panotaichi.map.gaussians import GaussianMap, MapSnapshot
from panotaichi.map.render import render_snapshot
from panotaichi.slam.densify import densify_mask, gaussians_from_pixels
from panotaichi.slam.keyframes import Keyframes, View, view_from_state, view_of, view_state
from panotaichi.slam.mapping import map_window
from panotaichi.slam.pose import constant_velocity, world_to_camera
from panotaichi.slam.tracking import TrackResult, track_frame
from panotaichi.types import Frame, Intrinsics, RenderOutput


class MapResult(NamedTuple):
    is_keyframe: bool
    added: int  # Gaussians added by densification (or initialisation)
    pruned: int
    n_gaussians: int
    loss: float  # mean mapping loss of the last iterations
    iterations: int
    seconds: float
    window: list  # [(Frame, c2w (4,4))]: the views optimised, the current frame first
    replay: list  # [(Frame, c2w)]: `panoptic.replay_views` keyframes drawn from outside the window


class SlamCore:
    """RGB-D Gaussian SLAM (SplaTAM-style, PanoSLAM's semantic initialisation) on one map."""

    def __init__(self, cfg: Config, intrinsics: Intrinsics):
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.device = backend.torch_device()
        self.gmap = GaussianMap(cfg.map.max_gaussians, device=self.device)
        self.keyframes = Keyframes(intrinsics, seed=cfg.mapping.seed)
        self.poses: dict[int, np.ndarray] = {}  # frame index -> tracked c2w
        self.scene_radius = 0.0
        self._recent: list[np.ndarray] = []  # the last two tracked poses, for constant velocity
        self._init_index: int | None = None  # the frame that initialised the map
        self._init_added = 0
        self._snapshot: MapSnapshot | None = None
        self._gen = torch.Generator().manual_seed(cfg.mapping.seed)
        use_odometry = cfg.tracking.init == "odometry" and not cfg.tracking.use_gt_poses
        self._odometry = None
        if use_odometry:  # open3d only where it is asked for: the core runs without it (tools/gpu_check.py)
            from panotaichi.slam.odometry import FrameOdometry

            self._odometry = FrameOdometry(intrinsics, cfg.tracking.odometry_method, cfg.tracking.odometry_anchor_every)

    # -- tracking ------------------------------------------------------------------------------
    def track(self, frame: Frame) -> TrackResult:
        """Estimate the frame's c2w pose; the first frame initialises the map at pose_gt or identity."""
        t0 = time.perf_counter()
        tcfg = self.cfg.tracking
        if tcfg.use_gt_poses and frame.pose_gt is None:
            raise InputError(f"frame {frame.name} has no ground-truth pose (tracking.use_gt_poses is set)")
        loss, iterations, start = 0.0, 0, ""
        predicted = None
        if self._odometry is not None:
            expected = constant_velocity(*self._recent) if len(self._recent) == 2 else None
            predicted = self._odometry.predict(frame, expected)
        if self._init_index is None:
            pose = np.eye(4) if frame.pose_gt is None else np.asarray(frame.pose_gt, np.float64)
            self._initialise(view_of(frame, pose, self.device))
        elif tcfg.use_gt_poses:
            pose = np.asarray(frame.pose_gt, np.float64)
        else:
            guess, start = self._guess(predicted)
            view = view_of(frame, guess, self.device)
            pose, loss, iterations = track_frame(self._snapshot, view, guess, self.intrinsics, tcfg)
        self.poses[frame.index] = pose
        self._recent = (self._recent + [pose])[-2:]
        if self._odometry is not None:
            self._odometry.settle(pose)
        return TrackResult(pose, float(loss), iterations, time.perf_counter() - t0, start)

    def _guess(self, predicted: np.ndarray | None) -> tuple[np.ndarray, str]:
        """Tracking's starting pose and what gave it (TrackResult.start): the odometry's where
        there is one, else constant velocity (Eq. 8), else the last pose."""
        if predicted is not None:
            return predicted, "odometry"
        if len(self._recent) == 2:
            return constant_velocity(*self._recent), "constant velocity"
        return self._recent[-1], "last pose"

    def _initialise(self, view: View) -> None:
        """One Gaussian per valid depth pixel (every map.init_subsample-th), PanoSLAM's rule."""
        valid = view.depth > 0
        if not bool(valid.any()):
            raise InputError(f"frame {view.frame.name} has no valid depth to initialise the map from")
        self.scene_radius = float(view.depth.max()) / self.cfg.mapping.scene_radius_depth_ratio
        means, colors, radius = gaussians_from_pixels(
            view.color, view.depth, valid, view.c2w, self.intrinsics, self.cfg.map.init_subsample
        )
        with self.gmap.lock:
            self._init_added = self.gmap.add(means, colors, radius, self.cfg.map.init_opacity)
            self._init_index = view.frame.index
            self._snapshot = self.gmap.snapshot()

    # -- mapping -------------------------------------------------------------------------------
    def map(self, frame: Frame, pose: np.ndarray) -> MapResult:
        """Densify at `pose`, then optimise the map over the frame and its best-overlapping keyframes;
        a frame that is not mapped (`mapping.every`) gets a MapResult with an empty window."""
        t0 = time.perf_counter()
        mcfg = self.cfg.mapping
        is_keyframe = frame.index % mcfg.keyframe_every == 0
        if not (is_keyframe or frame.index == self._init_index or frame.index % mcfg.every == 0):
            return MapResult(False, 0, 0, self.gmap.n, 0.0, 0, time.perf_counter() - t0, [], [])
        view = view_of(frame, pose, self.device)
        with self.gmap.lock:
            added = self._init_added if frame.index == self._init_index else self._densify(view)
            window = self.keyframes.window(view, mcfg.window)
            loss, iterations, pruned = map_window(
                self.gmap, window, self.intrinsics, mcfg, self.scene_radius * mcfg.prune_max_radius_frac, self._gen
            )
            if is_keyframe:
                self.keyframes.add(view)
            self._snapshot = self.gmap.snapshot()
            n = self.gmap.n
        return MapResult(
            is_keyframe,
            added,
            pruned,
            n,
            loss,
            iterations,
            time.perf_counter() - t0,
            [(v.frame, v.c2w) for v in window],
            self._replay(window, frame.index),
        )

    def _replay(self, window: list, index: int) -> list:
        """Keyframes drawn uniformly from those outside the window, for lifting to revisit; the
        draw depends on the frame index only, so it neither moves mapping's random stream nor
        needs a checkpoint."""
        count = self.cfg.panoptic.replay_views if self.cfg.panoptic.enabled else 0
        inside = {id(v) for v in window}
        rest = [kf for kf in self.keyframes.views if id(kf) not in inside]
        if not count or not rest:
            return []
        pick = np.random.default_rng((self.cfg.mapping.seed, index)).permutation(len(rest))[:count]
        return [(rest[i].frame, rest[i].c2w) for i in pick]

    def _densify(self, view: View) -> int:
        """Add Gaussians where the paper's densification mask (Eq. 5) is set; caller holds the lock.
        Without the panoptic stages the semantic layer never trains, so its silhouette is left out."""
        layers = "both" if self.cfg.panoptic.enabled else "color"
        with torch.no_grad():
            snap = self.gmap.activated()
            out = render_snapshot(snap, world_to_camera(snap.means, view.c2w), self.intrinsics, layers=layers)
            mask = densify_mask(out, view.depth, self.cfg.densify)
        means, colors, radius = gaussians_from_pixels(
            view.color, view.depth, mask, view.c2w, self.intrinsics, self.cfg.map.init_subsample
        )
        return self.gmap.add(means, colors, radius, self.cfg.map.init_opacity)

    # -- rendering, checkpoints ----------------------------------------------------------------
    def render(self, pose: np.ndarray, layers: str = "both") -> RenderOutput:
        """Detached render of the latest map snapshot at c2w `pose` (4,4)."""
        snap = self._snapshot
        if snap is None:
            raise RuntimeError("the map is empty: track the first frame before rendering")
        with torch.no_grad():
            return render_snapshot(snap, world_to_camera(snap.means, pose), self.intrinsics, layers=layers)

    def state_dict(self) -> dict:
        """Everything needed to resume: map, keyframes, poses, velocity, random state."""
        with self.gmap.lock:
            return {
                "map": self.gmap.state_dict(),
                "keyframes": [view_state(v) for v in self.keyframes.views],
                # list() copies in one step: tracking may add a pose meanwhile
                "poses": {i: torch.from_numpy(p.copy()) for i, p in list(self.poses.items())},
                "recent": [torch.from_numpy(p.copy()) for p in list(self._recent)],
                "init_index": self._init_index,
                "scene_radius": self.scene_radius,
                "rng": self._gen.get_state(),
                "keyframe_rng": self.keyframes.generator.get_state(),
            }

    def load_state_dict(self, d: dict) -> None:
        with self.gmap.lock:
            self.gmap.load_state_dict(d["map"])
            self.keyframes.views = [view_from_state(v, self.device) for v in d["keyframes"]]
            self.poses = {int(i): p.numpy().copy() for i, p in d["poses"].items()}
            self._recent = [p.numpy().copy() for p in d["recent"]]
            self._init_index = d["init_index"]
            self.scene_radius = float(d["scene_radius"])
            self._gen.set_state(d["rng"])
            self.keyframes.generator.set_state(d["keyframe_rng"])
            if self._odometry is not None:
                self._odometry.reset()
            self._snapshot = self.gmap.snapshot() if self.gmap.n else None
