"""One SLAM run over a scene into a run folder (FORMATS.md): the only driver of the stages.

    RUN/config.toml      the full configuration of the run
    RUN/scene.json       which scene it was made on (io/scene_record.py; --resume and eval check it)
    RUN/recording.rrd    the Rerun recording (valid on a normal end, Ctrl-C and a stage failure)
    RUN/trajectory.txt   TUM poses of the frames done, rewritten after every frame
    RUN/checkpoint.pt    core + lifter state, every `pipeline.checkpoint_every` frames and at exit
    RUN/map.ply          the Gaussian map (3DGS PLY), at exit
    RUN/renders/         the final map rendered at every evaluated frame (eval's convention)
    RUN/panoptic/        the final map's panoptic labels at the same frames (COCO panoptic)
    RUN/metrics.json     timings, frames/s, Gaussians; with `evaluate`, the eval report

`--resume RUN` loads the checkpoint, reopens the scene after the last frame it holds and
continues the trajectory; the previous recording, cut back to the frames the checkpoint holds, is
kept as `recording.partK.rrd` and merged back into `recording.rrd` at the end (record/parts.py).
"""

from __future__ import annotations

import errno
import json
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from panotaichi.config import Config, save_config
from panotaichi.atomic import write_bytes
from panotaichi.errors import OutputError, UserError
from panotaichi.eval.report import write_render
from panotaichi.io import open_scene
from panotaichi.io.labels import PanopticWriter
from panotaichi.map import save_ply
from panotaichi.pipeline.checkpoint import save_checkpoint
from panotaichi.pipeline.folder import (
    RRD,
    check_writable,
    clear_run,
    holds_a_run,
    low_on_space,
    make_run_dir,
    resume_point,
    say,
)
from panotaichi.pipeline.runner import Runner, StageError, parse_fail_at
from panotaichi.io.scene_record import check_resume, scene_record, write_record
from panotaichi.pipeline.signals import Terminated, shielded
from panotaichi.pipeline.stages import (
    LiftingStage,
    MapClock,
    MappingStage,
    RecordingStage,
    SegmentationStage,
    TrackingStage,
    Trajectory,
    to_numpy,
)
from panotaichi.record.mcap_writer import McapRecorder
from panotaichi.record.parts import merge_parts, set_aside
from panotaichi.record.readback import has_footer
from panotaichi.record.rerun_recorder import RerunRecorder


def default_core(cfg: Config, intrinsics):
    try:
        from panotaichi.slam import SlamCore
    except ImportError as e:
        raise UserError(f"the SLAM core (panotaichi.slam.SlamCore) is not available: {e}") from None
    return SlamCore(cfg, intrinsics)


def default_lifter(cfg: Config, intrinsics, categories, gmap):
    """The panoptic lifter, or None (with the reason) when this build has none."""
    try:
        from panotaichi.panoptic import PanopticLifter
    except ImportError as e:
        return None, f"panoptic lifting is not available in this build ({e})"
    return PanopticLifter(cfg, intrinsics, categories, gmap), None


def default_labeler(cfg: Config):
    """The segmentation stage's labeller for `segment.segmenter` (UserError when it cannot be had)."""
    from panotaichi.segment import FrameLabeler, make_segmenter, stuff_enabled

    return FrameLabeler(make_segmenter(cfg.segment), stuff_enabled(cfg.segment))


def _slice_after(cfg: Config, done: int) -> Config:
    """The reader options that start after the first `done` frames of the sliced sequence."""
    r = cfg.reader
    return replace(
        cfg,
        reader=replace(
            r, start=r.start + done * r.stride, max_frames=max(r.max_frames - done, 0) if r.max_frames else 0
        ),
    )


def _offset_frames(scene, offset: int):
    for f in scene:
        yield f.with_(index=f.index + offset) if offset else f


def run(
    scene_dir: str | Path,
    cfg: Config,
    run_dir: str | Path,
    *,
    resume: bool = False,
    evaluate: bool = False,
    core_factory=default_core,
    lifter_factory=default_lifter,
    labeler_factory=default_labeler,
    progress: bool = True,
    force: bool = False,
) -> dict:
    """Run SLAM on the scene into run_dir; returns metrics.json's contents.

    Raises StageError when a stage fails and KeyboardInterrupt on Ctrl-C, after writing what
    was done so far. `force` starts over in a folder that holds a run. `core_factory(cfg,
    intrinsics)`, `lifter_factory(cfg, intrinsics, categories, gmap) -> (lifter or None, reason)`
    and `labeler_factory(cfg)` (with `segment.segmenter` set) build the stage objects.
    """
    start = _Start.check(Path(run_dir), cfg, resume, force)
    facts = _SceneFacts.read(scene_dir, cfg, labeler_factory)
    ctx = RunContext.open(start, facts, core_factory, lifter_factory, progress)
    return ctx.stream(evaluate)


@dataclass(frozen=True)
class _Start:
    """Where a run starts: its folder, its settings, the checkpoint it resumes (or None)."""

    run_dir: Path
    cfg: Config
    force: bool
    ck: dict | None

    @staticmethod
    def check(run_dir: Path, cfg: Config, resume: bool, force: bool) -> "_Start":
        parse_fail_at(cfg.pipeline.fail_at)  # a bad test hook fails before anything is written
        if resume and force:
            raise UserError("--resume continues a run and --force starts it over: pass one of them", run_dir)
        if not resume and holds_a_run(run_dir) and not force:
            raise UserError(
                "holds a run already: pass --resume to continue it, --force to start it over, or another --out", run_dir
            )
        return _Start(run_dir, cfg, force, resume_point(run_dir) if resume else None)

    @property
    def rows(self) -> list:
        return self.ck["rows"] if self.ck else []

    @property
    def offset(self) -> int:
        """Frames done before this invocation."""
        return self.rows[-1][0] + 1 if self.rows else 0


@dataclass(frozen=True)
class _SceneFacts:
    """What the run needs to know of its scene before the stages are built."""

    scene_dir: str | Path
    total: int
    intrinsics: object
    stored: object
    categories: dict | None
    has_gt: bool
    has_labels: bool
    reads_labels: bool  # the scene's own pseudo-labels are read (not segmenting, panoptic on)
    record: dict  # scene.json's contents
    labeler: object | None

    @staticmethod
    def read(scene_dir, cfg: Config, labeler_factory) -> "_SceneFacts":
        segmenting = bool(cfg.segment.segmenter) and cfg.panoptic.enabled
        labeler = labeler_factory(cfg) if segmenting else None
        reads_labels = cfg.panoptic.enabled and not segmenting
        full = open_scene(scene_dir, cfg.reader, pseudo_labels=reads_labels)
        categories = labeler.categories if segmenting else full.categories
        try:
            return _SceneFacts(
                scene_dir,
                len(full),
                full.intrinsics,
                full.stored,
                categories,
                full.has_poses,
                full.has_pseudo_labels or segmenting,
                reads_labels,
                scene_record(full, scene_dir, categories),
                labeler,
            )
        finally:
            full.close()


def _prepare_folder(start: _Start, facts: _SceneFacts) -> None:
    """Every check that can refuse the run, then the folder made (cleared with --force)."""
    run_dir, cfg = start.run_dir, start.cfg
    if start.ck is not None:
        check_resume(run_dir, facts.record)
    if cfg.record.mcap:
        check_writable(Path(cfg.record.mcap), "--mcap")
    if start.force:
        clear_run(run_dir)
    make_run_dir(run_dir)
    if start.ck is not None and start.offset >= facts.total and _finished(run_dir):
        raise UserError(f"the run is complete already ({len(start.rows)} frames): nothing to resume", run_dir)


def _finished(run_dir: Path) -> bool:
    """metrics.json says complete. A run whose checkpoint holds every frame without it died
    writing its outputs: resuming it writes them."""
    try:
        return json.loads((run_dir / "metrics.json").read_text()).get("status") == "complete"
    except (OSError, ValueError, AttributeError):
        return False


def _make_lifter(cfg: Config, facts: _SceneFacts, core, lifter_factory):
    """(the lifter or None, why there is none or None)."""
    if not cfg.panoptic.enabled:
        return None, "panoptic lifting is off (--no-panoptic)"
    if not facts.has_labels:
        return None, (
            f"the scene has no pseudo-labels ({Path(facts.scene_dir) / 'panoptic_pred'}/); "
            f"--segment yolov5s-seg (or `panotaichi label`) makes them"
        )
    return lifter_factory(cfg, facts.intrinsics, facts.categories, core.gmap)


@dataclass
class RunContext:
    """One invocation of `run`, opened (state restored, recorders and stages built), streamed
    through the Runner, and finished (everything written however it ended)."""

    start: _Start
    facts: _SceneFacts
    core: object
    lifter: object | None
    why: str | None  # why the run is geometry only, or None
    recorder: RerunRecorder
    trajectory: Trajectory
    mcap: McapRecorder | None
    bar: tqdm
    record: RecordingStage
    stages: list
    labels_out: object | None
    progress: bool
    stop: threading.Event = field(default_factory=threading.Event)
    scene: object | None = None  # the scene being streamed, once opened

    @staticmethod
    def open(start: _Start, facts: _SceneFacts, core_factory, lifter_factory, progress: bool) -> "RunContext":
        _prepare_folder(start, facts)
        run_dir, cfg, ck = start.run_dir, start.cfg, start.ck
        core = core_factory(cfg, facts.intrinsics)
        lifter, why = _make_lifter(cfg, facts, core, lifter_factory)
        if why:
            say(f"geometry only: {why}")
        if ck:
            core.load_state_dict(ck["core"])
            if lifter is not None and ck["lifter"] is not None:
                lifter.load_state_dict(ck["lifter"])
        save_config(cfg, run_dir / "config.toml")
        write_record(run_dir, facts.record)
        if ck is not None:
            set_aside(run_dir, start.offset, ck["recording_id"])
        recorder = RerunRecorder(
            run_dir / RRD,
            facts.intrinsics,
            facts.categories,
            cfg.record,
            recording_id=ck["recording_id"] if ck else None,
            has_gt=facts.has_gt,
        )
        trajectory = Trajectory(run_dir / "trajectory.txt", start.rows)
        recorder.restore_trajectory(trajectory.positions())
        mcap = McapRecorder(cfg.record.mcap, facts.intrinsics) if cfg.record.mcap else None
        bar = tqdm(
            total=facts.total,
            initial=start.offset,
            desc="stream",
            unit="frame",
            file=sys.stderr,
            disable=not progress,
            dynamic_ncols=True,
        )
        record = RecordingStage(core, lifter, trajectory, recorder, mcap, cfg.record, bar)
        ctx = RunContext(start, facts, core, lifter, why, recorder, trajectory, mcap, bar, record, [], None, progress)
        ctx.stages = ctx._stages(facts.labeler)
        return ctx

    def _stages(self, labeler) -> list:
        cfg = self.start.cfg
        # Sequential runs map frame t before tracking t+1 anyway; threaded ones wait only without overlap.
        clock = MapClock(self.stop) if not (cfg.pipeline.overlap or cfg.pipeline.sequential) else None
        stages = [
            TrackingStage(self.core, clock),
            MappingStage(self.core, clock),
            LiftingStage(self.lifter, cfg.pipeline.shed_lifting, cfg.pipeline.shed_max_run),
            self.record,
        ]
        if labeler is not None and self.lifter is not None:
            from panotaichi.segment.output import label_writer

            self.labels_out = label_writer(self.start.run_dir / "panoptic_pred", labeler, cfg.segment, force=False)
            stages.insert(0, SegmentationStage(labeler, self.facts.stored, self.labels_out))
        return stages

    # -- while streaming ------------------------------------------------------------------------
    def skipped(self) -> int:
        """Bad frames passed over since the run began (over every invocation)."""
        before = self.start.ck["skipped"] if self.start.ck else 0
        return before + (self.scene.skipped if self.scene is not None else 0)

    def checkpoint(self) -> None:
        self.recorder.flush()
        save_checkpoint(
            self.start.run_dir, self.core, self.lifter, self.trajectory.rows, self.recorder.recording_id, self.skipped()
        )

    def _due(self, f) -> bool:
        every = max(self.start.cfg.pipeline.checkpoint_every, 0)
        return every > 0 and (f.index + 1) % every == 0

    def _barrier(self, f) -> bool:
        # Frame 1 is tracked only once frame 0 is mapped: the bare initialisation has no
        # silhouette above the tracking threshold to track against.
        return f.index == 0 or self._due(f)

    def _run_stages(self) -> None:
        cfg, offset = self.start.cfg, self.start.offset
        if offset >= self.facts.total:
            return
        self.scene = open_scene(
            self.facts.scene_dir, _slice_after(cfg, offset).reader, pseudo_labels=self.facts.reads_labels
        )
        self.scene.keep_stored_color = self.labels_out is not None
        Runner(
            _offset_frames(self.scene, offset),
            self.stages,
            sequential=cfg.pipeline.sequential,
            queue_size=cfg.pipeline.queue_size,
            barrier=self._barrier,
            on_barrier=lambda f: self.checkpoint() if self._due(f) else None,
            fail_at=parse_fail_at(cfg.pipeline.fail_at),
            stop=self.stop,
        ).run()

    def stream(self, evaluate: bool) -> dict:
        """Run the stages over the rest of the scene, then `finish`; returns metrics.json's contents."""
        offset, why = self.start.offset, self.why
        status, t0 = "complete", time.perf_counter()
        self.recorder.event(
            f"run {'resumed at frame ' + str(offset) if offset else 'started'}: "
            f"{self.facts.scene_dir}{' (' + why + ')' if why else ''}"
        )
        try:
            self._run_stages()
        except StageError as e:
            status = "failed"
            self.recorder.event(str(e), "error")
            raise
        except KeyboardInterrupt as e:
            status = "interrupted"
            self.recorder.event(f"interrupted ({e.signal_name if isinstance(e, Terminated) else 'Ctrl-C'})", "warning")
            raise
        except BaseException as e:  # e.g. the scene became unreadable before the stages started
            status = "failed"
            self.recorder.event(f"{type(e).__name__}: {e}", "error")
            raise
        finally:
            self._close_labels()
            outcome = _Outcome(
                status, time.perf_counter() - t0, offset, self.skipped(), evaluate and status == "complete"
            )
            with shielded():
                metrics = self.finish(outcome)
            if self.scene is not None:
                self.scene.close()
        if metrics.get("write_failures"):
            full = "the disk is full: " if metrics["disk_full"] else ""
            raise OutputError(
                f"{full}could not write {', '.join(metrics['write_failures'])}; the run folder is "
                f"incomplete (free some space, then --resume {self.start.run_dir})",
                self.start.run_dir,
            )
        return metrics

    def _close_labels(self) -> None:
        self.bar.close()
        if self.labels_out is not None:
            try:
                self.labels_out.close()
            except OSError as e:  # panoptic.json keeps the frames of its last flush
                say(f"warning: could not write {self.labels_out.folder}: {e}")

    # -- at the end -----------------------------------------------------------------------------
    def finish(self, outcome: "_Outcome") -> dict:
        """Everything that must reach the disk however the run ended; each step on its own. What
        could not be written is listed in metrics["write_failures"]."""
        out = _Attempts(self.start.run_dir)
        run_dir, cfg, rows = self.start.run_dir, self.start.cfg, self.trajectory.rows
        out.attempt("the checkpoint", self.checkpoint)
        if rows:
            out.attempt("map.ply", lambda: save_ply(self.core.gmap, run_dir / "map.ply"))
        if outcome.status == "complete" and rows:
            out.attempt(
                "the final renders",
                lambda: _final_outputs(
                    run_dir, cfg, self.core, self.lifter, self.trajectory, self.facts.categories, self.progress
                ),
            )
        metrics = self._metrics(outcome)
        if outcome.evaluate:

            def score():
                from panotaichi.eval.report import evaluate_run, json_ready

                metrics["eval"] = json_ready(
                    evaluate_run(run_dir, self.facts.scene_dir, cfg.reader, cfg.eval, progress=self.progress)
                )

            out.attempt("the evaluation", score)
        out.attempt(
            "metrics.json",
            lambda: write_bytes(run_dir / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode()),
        )
        self._close_recordings(outcome.status, metrics, out)
        if out.failed:
            metrics["write_failures"] = out.failed
            metrics["disk_full"] = out.disk_full or low_on_space(run_dir)
        return metrics

    def _metrics(self, outcome: "_Outcome") -> dict:
        rows, record = self.trajectory.rows, self.record
        done, seconds = len(rows) - outcome.offset, outcome.seconds
        metrics = {
            "status": outcome.status,
            "frames": len(rows),
            "frames_this_session": done,
            "skipped_frames": outcome.skipped,
            "seconds": seconds,
            "fps": done / seconds if seconds > 0 else None,
            "sequential": self.start.cfg.pipeline.sequential,
            "seconds_per_frame": {st: float(np.mean(v)) for st, v in record.seconds.items()},
            "gaussians": int(self.core.gmap.n),
            "panoptic": self.lifter is not None,
        }
        if record.ate_cm is not None:
            metrics["ate_rmse_cm_online"] = record.ate_cm
        return metrics

    def _close_recordings(self, status: str, metrics: dict, out: "_Attempts") -> None:
        recorder = self.recorder
        recorder.event(f"run {status}: {len(self.trajectory.rows)} frames, {metrics['gaussians']} Gaussians")
        recorder.close()
        complete = has_footer(recorder.path)
        if recorder.warning:
            say(f"warning: {recorder.warning}" + (f" (the file {recorder.path} is complete)" if complete else ""))
        if not complete:
            out.failed.append(f"{RRD} (cut short)")
        if self.mcap is not None:
            out.attempt("the MCAP", self.mcap.close)
        merge_warning = merge_parts(self.start.run_dir)
        if merge_warning:
            say(f"warning: {merge_warning}")


@dataclass(frozen=True)
class _Outcome:
    """How this invocation of `run` went (a resumed run has one per resume)."""

    status: str  # complete | interrupted | failed
    seconds: float
    offset: int  # frames done before this invocation
    skipped: int  # bad frames passed over, since the run began
    evaluate: bool


class _Attempts:
    """Output steps run one by one, each failure noted (one failed output must not cost the others)."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.failed: list[str] = []
        self.disk_full = False

    def attempt(self, what: str, fn) -> None:
        try:
            fn()
        except Exception as e:
            say(f"warning: could not write {what}: {type(e).__name__}: {e}")
            self.failed.append(what)
            # torch reports a full disk as a bare position mismatch: ask the file system too.
            self.disk_full = self.disk_full or getattr(e, "errno", None) == errno.ENOSPC or low_on_space(self.run_dir)


def _final_outputs(run_dir, cfg, core, lifter, trajectory, categories, progress) -> None:
    """Render the final map at every evaluated frame's estimated pose: renders/ and panoptic/."""
    every = max(cfg.eval.eval_every, 1)
    picks = [r for r in trajectory.rows if r[0] % every == 0]
    writer = PanopticWriter(run_dir / "panoptic", categories, flush_every=25) if lifter is not None else None
    for index, name, _, pose in tqdm(
        picks, desc="final renders", unit="frame", file=sys.stderr, disable=not progress, leave=False
    ):
        out = core.render(pose, layers="color")
        write_render(run_dir, name, np.clip(to_numpy(out.color), 0, 1), to_numpy(out.depth))
        if writer is not None:
            ids, segments = lifter.render_panoptic(pose)
            writer.write(name, ids, segments, image_id=index)
    if writer is not None:
        writer.close()
