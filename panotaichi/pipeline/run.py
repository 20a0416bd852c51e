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

import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from panotaichi.config import Config, save_config
from panotaichi.errors import OutputError, UserError
from panotaichi.io import open_scene
from panotaichi.io.scene_record import write_record
from panotaichi.memory import release_free_memory
from panotaichi.pipeline.checkpoint import save_checkpoint
from panotaichi.pipeline.finish import Outcome, finish_run
from panotaichi.pipeline.folder import RRD, say
from panotaichi.pipeline.runner import Runner, StageError, parse_fail_at
from panotaichi.pipeline.signals import Terminated, shielded
from panotaichi.pipeline.stages import (
    LiftingStage,
    MapClock,
    MappingStage,
    RecordingStage,
    SegmentationStage,
    TrackingStage,
    Trajectory,
)
from panotaichi.pipeline.start import RunStart, SceneFacts, make_lifter, offset_frames, prepare_folder, slice_after
from panotaichi.record.mcap_writer import McapRecorder
from panotaichi.record.parts import set_aside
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
    start = RunStart.check(Path(run_dir), cfg, resume, force)
    facts = SceneFacts.read(scene_dir, cfg, labeler_factory)
    ctx = RunContext.open(start, facts, core_factory, lifter_factory, progress)
    return ctx.stream(evaluate)


@dataclass
class RunContext:
    """One invocation of `run`, opened (state restored, recorders and stages built), streamed
    through the Runner, and finished (everything written however it ended)."""

    start: RunStart
    facts: SceneFacts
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
    def open(start: RunStart, facts: SceneFacts, core_factory, lifter_factory, progress: bool) -> "RunContext":
        prepare_folder(start, facts)
        run_dir, cfg, ck = start.run_dir, start.cfg, start.ck
        core = core_factory(cfg, facts.intrinsics)
        lifter, why = make_lifter(cfg, facts, core, lifter_factory)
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
        release_free_memory()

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
            self.facts.scene_dir, slice_after(cfg, offset).reader, pseudo_labels=self.facts.reads_labels
        )
        self.scene.keep_stored_color = self.labels_out is not None
        Runner(
            offset_frames(self.scene, offset),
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
            outcome = Outcome(
                status, time.perf_counter() - t0, offset, self.skipped(), evaluate and status == "complete"
            )
            with shielded():
                metrics = finish_run(self, outcome)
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
