"""The Rerun recording of a run: every frame's inputs, renders, labels, camera, trajectories, metrics.

Entity layout (timeline `frame` = the frame's index in the sequence):

    world                          ViewCoordinates RDF (poses are OpenCV camera-to-world)
    world/camera                   Transform3D: the estimated camera-to-world pose
    world/camera/image             Pinhole of the (resized) intrinsics
    world/camera/image/input/{rgb,depth,semantic,instance}   the frame and its pseudo-labels
    world/camera/image/render/{rgb,depth,semantic,instance}  the map rendered at the pose
    world/trajectory/{estimated,gt}                           LineStrips3D of the path so far
    world/map                      Points3D of the Gaussian centres every `map_points_every` frames
    metrics/...                    Scalars (tracking loss and iterations, PSNR, depth L1, ...)
    events                         TextLog (keyframes, pruning, skipped frames, warnings, errors)

The .rrd is written by a FileSink with a footer; `close()` flushes and writes it, and is meant to
be called from a `finally` so that a Ctrl-C or a failing stage still leaves a complete file.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from panotaichi.config import RecordConfig
from panotaichi.record.blueprint import default_blueprint
from panotaichi.types import Category, Intrinsics, PanopticLabels, Segment

APP_ID = "panotaichi"
CAM = "world/camera"
IMG = "world/camera/image"
LEVELS = {
    "info": rr.TextLogLevel.INFO,
    "warning": rr.TextLogLevel.WARN,
    "error": rr.TextLogLevel.ERROR,
    "debug": rr.TextLogLevel.DEBUG,
}


@dataclass
class FrameLog:
    """What the recorder logs for one frame. Images are numpy at the frame's resolution.

    color (H,W,3) uint8 and depth (H,W) float32 metres: the input; render_color (H,W,3) float in
    [0,1] and render_depth (H,W) metres: the map at `pose` (4,4 camera-to-world); panoptic: the
    rendered (ids (H,W) int32, segments) or None; pseudo_labels: the input labels or None;
    map_points: (means (N,3), colors (N,3) in [0,1]) or None.
    """

    index: int
    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    render_color: np.ndarray | None = None
    render_depth: np.ndarray | None = None
    panoptic: tuple[np.ndarray, dict[int, Segment]] | None = None
    pseudo_labels: PanopticLabels | None = None
    pose_gt: np.ndarray | None = None
    scalars: dict[str, float] = field(default_factory=dict)
    events: list[tuple[str, str]] = field(default_factory=list)  # (level, text)
    map_points: tuple[np.ndarray, np.ndarray] | None = None


def grpc_url(addr: str) -> str:
    """'host:port' or a full rerun+http:// URL -> the URL of a viewer's gRPC proxy."""
    if "://" in addr:
        return addr
    return f"rerun+http://{addr or '127.0.0.1:9876'}/proxy"


def _semantic(ids: np.ndarray, segments: dict[int, Segment]) -> np.ndarray:
    """ids (H,W) -> (H,W) uint16 category id per pixel, 0 = void (COCO category ids start at 1)."""
    sem = PanopticLabels(ids=ids, segments=segments, categories={}).semantic()
    return np.where(sem < 0, 0, sem).astype(np.uint16)


# Instance ids of the map (thing = region index + 1, stuff above) get fixed colours, so one
# instance keeps its colour in every frame and every viewer session.
INSTANCE_COLOURS = 1024


def _instance_context() -> rr.AnnotationContext:
    """Hues spread by the golden ratio: neighbouring ids get clearly different colours."""
    infos = [rr.AnnotationInfo(id=0, label="void", color=(0, 0, 0))]
    for i in range(1, INSTANCE_COLOURS):
        h = (i * 0.618033988749895) % 1.0
        hsv = np.uint8([[[int(h * 180), 200 if i % 2 else 255, 255 if i % 3 else 190]]])
        infos.append(rr.AnnotationInfo(id=i, color=tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])))
    return rr.AnnotationContext(infos)


def _instance(ids: np.ndarray) -> np.ndarray:
    """Segment ids as a SegmentationImage; ids beyond uint16 fold (only colours depend on them)."""
    return (np.asarray(ids, dtype=np.int64) % 65536).astype(np.uint16)


class _EventHandler(logging.Handler):
    """Forwards the package's warnings (skipped frames, ...) to the recording's event log."""

    def __init__(self, recorder: "RerunRecorder"):
        super().__init__(logging.WARNING)
        self.recorder = recorder

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.recorder.event(record.getMessage(), "error" if record.levelno >= logging.ERROR else "warning")
        except Exception:  # a logging handler must never raise
            self.handleError(record)


DISCONNECT_TIMEOUT_S = 60.0  # a healthy file sink finishes a large recording in seconds
STUCK = threading.Event()  # a sink would not finish: the process must not wait on rerun at exit


class RerunRecorder:
    """Writes `path` (.rrd) and optionally streams to a viewer (`spawn` / `connect`).

    recording_id: keep the same id across a resumed run so the viewer merges the parts.
    """

    def __init__(
        self,
        path: str | Path,
        intrinsics: Intrinsics,
        categories: dict[int, Category] | None,
        cfg: RecordConfig,
        recording_id: str | None = None,
        has_gt: bool = False,
    ):
        self.path = Path(path)
        self.cfg = cfg
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.recording_id = str(self.rec.get_recording_id())
        blueprint = default_blueprint(has_labels=categories is not None, has_gt=has_gt)
        sinks = [rr.FileSink(str(self.path))]
        if cfg.spawn:
            # connect=False: the viewer's gRPC sink is added next to the file, not instead of it.
            rr.spawn(connect=False, recording=self.rec)
            sinks.append(rr.GrpcSink(grpc_url("")))
        elif cfg.connect:
            sinks.append(rr.GrpcSink(grpc_url(cfg.connect)))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        self._closed = False
        self.warning: str | None = None  # set by close() when a viewer sink failed
        self._est: list[np.ndarray] = []  # positions (3,) so far, for the trajectory strips
        self._gt: list[np.ndarray] = []
        self._gt_anchor: np.ndarray | None = None  # maps GT into the estimate's world (first frame)
        self._static(intrinsics, categories)
        self._handler = _EventHandler(self)
        logging.getLogger("panotaichi").addHandler(self._handler)

    def _static(self, K: Intrinsics, categories: dict[int, Category] | None) -> None:
        rr_log = self.rec.log
        rr_log("world", rr.ViewCoordinates.RDF, static=True)
        rr_log(
            IMG,
            rr.Pinhole(
                image_from_camera=K.K,
                resolution=[K.width, K.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.3,
            ),
            static=True,
        )
        if categories:
            ctx = rr.AnnotationContext(
                [rr.AnnotationInfo(id=c.id, label=c.name, color=tuple(c.color)) for c in categories.values()]
            )
            rr_log(f"{IMG}/input/semantic", ctx, static=True)
            rr_log(f"{IMG}/render/semantic", ctx, static=True)
            rr_log(f"{IMG}/render/instance", _instance_context(), static=True)

    def _image(self, entity: str, rgb: np.ndarray) -> None:
        """rgb (H,W,3) uint8; JPEG keeps long recordings small unless jpeg_quality = 0."""
        if self.cfg.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            if ok:
                self.rec.log(entity, rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
                return
        self.rec.log(entity, rr.Image(rgb))

    def _depth(self, entity: str, depth: np.ndarray) -> None:
        """depth (H,W) metres as uint16 millimetres (half the bytes of float32, compresses well)."""
        mm = np.clip(np.nan_to_num(depth) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
        self.rec.log(entity, rr.DepthImage(mm, meter=1000.0))

    def log_frame(self, f: FrameLog) -> None:
        rec = self.rec
        rec.set_time("frame", sequence=int(f.index))
        R, t = f.pose[:3, :3], f.pose[:3, 3]
        rec.log(CAM, rr.Transform3D(translation=t, mat3x3=R))
        self._image(f"{IMG}/input/rgb", f.color)
        self._depth(f"{IMG}/input/depth", f.depth)
        if f.pseudo_labels is not None:
            rec.log(
                f"{IMG}/input/semantic", rr.SegmentationImage(_semantic(f.pseudo_labels.ids, f.pseudo_labels.segments))
            )
            rec.log(f"{IMG}/input/instance", rr.SegmentationImage(_instance(f.pseudo_labels.ids)))
        if f.render_color is not None:
            rgb = (np.clip(f.render_color, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            self._image(f"{IMG}/render/rgb", rgb)
        if f.render_depth is not None:
            self._depth(f"{IMG}/render/depth", f.render_depth)
        if f.panoptic is not None:
            ids, segments = f.panoptic
            rec.log(f"{IMG}/render/semantic", rr.SegmentationImage(_semantic(ids, segments)))
            rec.log(f"{IMG}/render/instance", rr.SegmentationImage(_instance(ids)))
        self._est.append(np.asarray(t, dtype=np.float64))
        rec.log("world/trajectory/estimated", rr.LineStrips3D([np.stack(self._est)], colors=[(255, 120, 0)]))
        if f.pose_gt is not None:
            if self._gt_anchor is None:
                self._gt_anchor = f.pose @ np.linalg.inv(f.pose_gt)
            self._gt.append((self._gt_anchor @ f.pose_gt)[:3, 3])
            rec.log("world/trajectory/gt", rr.LineStrips3D([np.stack(self._gt)], colors=[(0, 200, 80)]))
        if f.map_points is not None:
            means, colors = f.map_points
            rec.log("world/map", rr.Points3D(means, colors=np.clip(colors, 0.0, 1.0), radii=0.005))
        for name, value in f.scalars.items():
            if value is not None and np.isfinite(value):
                rec.log(f"metrics/{name}", rr.Scalars(float(value)))
        for level, text in f.events:
            self.event(text, level)

    def restore_trajectory(self, positions: np.ndarray) -> None:
        """positions (N,3): the estimated path of the frames done before a resume."""
        self._est = [np.asarray(p, dtype=np.float64) for p in positions]

    def event(self, text: str, level: str = "info") -> None:
        """A line in the event log at the current frame (call from the recording thread)."""
        self.rec.log("events", rr.TextLog(text, level=LEVELS.get(level, rr.TextLogLevel.INFO)))

    def flush(self) -> None:
        """Hand everything logged so far to the file, so that the frames a checkpoint holds are on
        disk should the process be killed; a sink that does not answer is left for close() to report."""
        try:
            self.rec.flush(timeout_sec=5.0)
        except RuntimeError:
            pass

    def close(self) -> None:
        """Flush everything and write the footer; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        logging.getLogger("panotaichi").removeHandler(self._handler)
        try:
            self.rec.flush(timeout_sec=30.0)
        except RuntimeError as e:  # a viewer (--connect / --spawn) out of reach, or the file sink failed
            self.warning = f"not everything logged reached its sinks: {e}"
        finally:
            self._disconnect()

    def _disconnect(self) -> None:
        """End the sinks (the file sink writes the footer). After a failed write (a full disk)
        rerun's disconnect can wait forever for the file sink's dead writer, so it runs on a
        watchdog thread; past DISCONNECT_TIMEOUT_S the file is left cut and the process marked
        `stuck`, for the command to exit without waiting on rerun's exit handlers."""
        done = threading.Event()

        def disconnect() -> None:
            self.rec.disconnect()
            done.set()

        threading.Thread(target=disconnect, name="rrd-disconnect", daemon=True).start()
        if not done.wait(DISCONNECT_TIMEOUT_S):
            STUCK.set()
            self.warning = (
                f"the recording's file sink did not finish within {DISCONNECT_TIMEOUT_S:g} s "
                f"(a write to {self.path} failed)"
            )
