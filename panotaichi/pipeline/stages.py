"""The stage objects of a run: segmentation, tracking, mapping, lifting, recording. The runner
schedules them.

Each stage reads what earlier stages put in `frame.results` (types.FrameResults) and adds its own:

    segmentation  (with --segment) sets frame.pseudo_labels, writes RUN/panoptic_pred/
    tracking   results.pose (4,4) c2w, results.track TrackResult
    mapping    results.map MapResult
    lifting    results.lift LiftStats, or None (geometry-only runs, frames shed)
    recording  logs to the .rrd / MCAP, appends the trajectory, advances the progress bar

Events for the recording's text log go to results.events as (level, text): logging time in
Rerun is per thread, so only the recording stage logs.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from panotaichi.atomic import replacing
from panotaichi.config import RecordConfig
from panotaichi.eval.image import depth_l1, psnr
from panotaichi.eval.trajectory import ate_rmse
from panotaichi.geometry import write_tum_trajectory
from panotaichi.record.rerun_recorder import FrameLog, RerunRecorder
from panotaichi.types import Frame


def to_numpy(x) -> np.ndarray:
    """A torch tensor (any device) or array-like as a numpy array."""
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


class MapClock:
    """The index of the last frame mapped, for a tracking stage that waits for it (no overlap)."""

    def __init__(self, stop: threading.Event):
        self.stop = stop
        self.last = -1
        self._cv = threading.Condition()

    def mapped(self, index: int) -> None:
        with self._cv:
            self.last = index
            self._cv.notify_all()

    def wait(self, index: int) -> None:
        """Block until frame `index` is mapped or the run stops."""
        with self._cv:
            while self.last < index and not self.stop.is_set():
                self._cv.wait(0.1)


class SegmentationStage:
    """Labels each frame with a segmenter (segment.labeler.FrameLabeler) so that lifting finds its
    pseudo-labels, and writes the labels as `panotaichi label` would (writer: a PanopticWriter;
    stored: the scene's io.registration.StoredColor). Runs first, so it overlaps the tracking and
    mapping of earlier frames."""

    name = "segmentation"

    def __init__(self, labeler, stored, writer):
        self.labeler = labeler
        self.stored = stored
        self.writer = writer

    def process(self, frame: Frame) -> Frame:
        labels = self.labeler.label(frame, self.stored)
        self.writer.write(frame.name, labels.stored.ids, labels.stored.segments, image_id=frame.name)
        return frame.with_(pseudo_labels=labels.frame, stored_color=None)


class TrackingStage:
    """clock: wait for the previous frame's mapping before tracking (pipeline.overlap off)."""

    name = "tracking"

    def __init__(self, core, clock: MapClock | None = None):
        self.core = core
        self.clock = clock
        self._prev: int | None = None

    def process(self, frame: Frame) -> Frame:
        if self.clock is not None and self._prev is not None:
            t0 = time.perf_counter()
            self.clock.wait(self._prev)
            frame.results.seconds["tracking_wait"] = time.perf_counter() - t0
        self._prev = frame.index
        res = self.core.track(frame)
        frame.results.pose = np.asarray(res.pose, dtype=np.float64)
        frame.results.track = res
        if res.start not in ("", "odometry") and self.core.cfg.tracking.init == "odometry":
            said = f"frame {frame.index}: no odometry step, tracking started from {res.start}"
            frame.results.events.append(("info", said))
        return frame


class MappingStage:
    name = "mapping"

    def __init__(self, core, clock: MapClock | None = None):
        self.core = core
        self.clock = clock

    def process(self, frame: Frame) -> Frame:
        res = self.core.map(frame, frame.results.pose)
        frame.results.map = res
        if self.clock is not None:
            self.clock.mapped(frame.index)
        ev = frame.results.events
        if res.is_keyframe:
            ev.append(("info", f"frame {frame.index}: keyframe, window of {len(res.window)} views"))
        if res.added:
            ev.append(("debug", f"frame {frame.index}: {res.added} Gaussians added"))
        if res.pruned:
            ev.append(("info", f"frame {frame.index}: {res.pruned} Gaussians pruned"))
        return frame


class LiftingStage:
    """Spatial-temporal lifting of the pseudo-labels into the map's semantic layer, over the views
    each mapping step optimised (the window: the current frame and its best-overlapping keyframes).

    lifter None: the run is geometry only and this stage passes frames through. sheds: in a
    threaded run, frames that newer ones wait behind are skipped (see runner.py), so the
    semantic layer falls behind the geometry instead of holding the pipeline back; at most
    `max_skips` in a row (0: no bound), so that every part of the sequence still gets lifted.
    """

    name = "lifting"

    def __init__(self, lifter, sheds: bool = False, max_skips: int = 0):
        self.lifter = lifter
        self.sheds = sheds and lifter is not None
        self.max_skips = max_skips

    def skip(self, frame: Frame) -> Frame:
        frame.results.events.append(("debug", f"frame {frame.index}: lifting skipped (newer frames waited)"))
        frame.results.seconds[self.name] = 0.0
        return frame

    def process(self, frame: Frame) -> Frame:
        res = frame.results.map
        if self.lifter is not None and res.window:
            frame.results.lift = self.lifter.lift(res.window, res.replay)
        return frame


class Trajectory:
    """The poses of the frames done so far; trajectory.txt is rewritten atomically after each."""

    def __init__(self, path: Path, rows: list | None = None):
        self.path = path
        self.rows: list[tuple[int, str, float, np.ndarray]] = list(rows or [])  # (index, name, t, pose)

    def append(self, frame: Frame, pose: np.ndarray) -> None:
        self.rows.append((frame.index, frame.name, float(frame.timestamp), pose))
        self.write()

    def write(self) -> None:
        with replacing(self.path) as tmp:
            write_tum_trajectory(tmp, [r[2] for r in self.rows], [r[3] for r in self.rows])

    def positions(self) -> np.ndarray:
        return np.array([r[3][:3, 3] for r in self.rows]).reshape(-1, 3)


class RecordingStage:
    """Logs the frame, with the map rendered at its estimated pose every `renders_every`-th frame,
    and appends the trajectory."""

    name = "recording"

    def __init__(
        self,
        core,
        lifter,
        trajectory: Trajectory,
        recorder: RerunRecorder | None,
        mcap=None,
        cfg: RecordConfig = RecordConfig(),
        progress=None,
    ):
        self.core = core
        self.lifter = lifter
        self.trajectory = trajectory
        self.recorder = recorder
        self.mcap = mcap
        self.map_points_every = max(0, cfg.map_points_every)
        self.map_points_max = max(1, cfg.map_points_max)
        self.renders_every = max(1, cfg.renders_every)
        self.progress = progress
        self.ate_pairs: list[tuple[np.ndarray, np.ndarray]] = []  # (estimated, true) positions (3,)
        self.seconds: dict[str, list[float]] = {}  # stage -> seconds per frame
        self.starts: dict[str, int] = {}  # tracking's starting guess (TrackResult.start) -> frames
        self.ate_cm: float | None = None
        self._last: int | None = None  # index of the previous frame recorded

    def process(self, frame: Frame) -> Frame:
        t0 = time.perf_counter()
        pose = frame.results.pose
        scalars: dict[str, float] = {}
        color, depth, panoptic = self._renders(frame, pose, scalars)
        self._stage_scalars(frame, scalars)
        self._note_gaps(frame)
        self._online_ate(frame, pose, scalars)
        if self.recorder is not None:
            self.recorder.log_frame(
                FrameLog(
                    index=frame.index,
                    color=frame.color,
                    depth=frame.depth,
                    pose=pose,
                    render_color=color,
                    render_depth=depth,
                    panoptic=panoptic,
                    pseudo_labels=frame.pseudo_labels,
                    pose_gt=frame.pose_gt,
                    scalars=scalars,
                    events=frame.results.events,
                    map_points=self._map_points(frame),
                )
            )
        if self.mcap is not None:
            self.mcap.write_frame(frame.timestamp, frame.color, frame.depth, pose, color)
        self.trajectory.append(frame, pose)  # last: a frame in trajectory.txt is in the recording too
        self._advance_progress(frame)
        # The runner times a stage after it returns; this one's own time only goes to metrics.json.
        self.seconds.setdefault(self.name, []).append(time.perf_counter() - t0)
        return frame

    def _renders(self, frame: Frame, pose: np.ndarray, scalars: dict):
        """(colour (H,W,3) in [0,1], depth (H,W), panoptic or None) of the map at `pose` on every
        renders_every-th frame, with their PSNR and depth L1 in scalars; else three Nones."""
        if frame.index % self.renders_every != 0:
            return None, None, None
        out = self.core.render(pose, layers="color")
        color, depth = np.clip(to_numpy(out.color), 0.0, 1.0), to_numpy(out.depth)
        scalars["quality/psnr"] = psnr(color, frame.color.astype(np.float32) / 255.0)
        scalars["quality/depth_l1_cm"] = depth_l1(depth, frame.depth) * 100
        panoptic = self.lifter.render_panoptic(pose) if self.lifter is not None else None
        return color, depth, panoptic

    def _stage_scalars(self, frame: Frame, scalars: dict) -> None:
        """The stages' losses, the map's size and the stage times (also kept for metrics.json)."""
        tr, mp, lift = frame.results.track, frame.results.map, frame.results.lift
        if tr is not None:
            scalars["tracking/loss"] = tr.loss
            scalars["tracking/iterations"] = tr.iterations
            if tr.start:
                self.starts[tr.start] = self.starts.get(tr.start, 0) + 1
        if mp is not None:
            scalars["map/gaussians"] = mp.n_gaussians
            if mp.iterations:
                scalars["mapping/loss"] = mp.loss
        if lift is not None:
            scalars["lifting/loss"] = lift.loss
        for st, s in frame.results.seconds.items():
            self.seconds.setdefault(st, []).append(s)
            scalars[f"time/{st}_ms"] = s * 1000.0

    def _note_gaps(self, frame: Frame) -> None:
        """A warning event for the frames the reader skipped before this one."""
        if self._last is not None and frame.index > self._last + 1:
            frame.results.events.append(("warning", f"frames {self._last + 1}..{frame.index - 1} skipped (unreadable)"))
        self._last = frame.index

    def _online_ate(self, frame: Frame, pose: np.ndarray, scalars: dict) -> None:
        """ATE over the frames of this process with ground truth (a resumed run's pairs start here)."""
        if frame.pose_gt is None:
            return
        self.ate_pairs.append((pose[:3, 3], np.asarray(frame.pose_gt)[:3, 3]))
        if len(self.ate_pairs) >= 3:
            est, gt = (np.array(x) for x in zip(*self.ate_pairs))
            self.ate_cm = ate_rmse(est, gt) * 100.0
            scalars["ate/ate_rmse_cm"] = self.ate_cm

    def _map_points(self, frame: Frame):
        """(centres (M,3), colours (M,3)) of at most map_points_max Gaussians every map_points_every-th
        frame, else None."""
        if not self.map_points_every or frame.index % self.map_points_every != 0:
            return None
        snap = self.core.gmap.snapshot()
        step = max(1, -(-len(snap.means) // self.map_points_max))  # every step-th, at most the cap
        return to_numpy(snap.means[::step]), to_numpy(snap.colors[::step])

    def _advance_progress(self, frame: Frame) -> None:
        if self.progress is None:
            return
        tr = frame.results.track
        post = {"loss": f"{tr.loss:.4f}" if tr is not None else "-"}
        if self.ate_cm is not None:
            post["ATE"] = f"{self.ate_cm:.2f}cm"
        self.progress.set_postfix(post, refresh=False)
        self.progress.update(1)
