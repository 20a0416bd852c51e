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
import shutil
import sys
import threading
import time
from dataclasses import dataclass, replace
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
from panotaichi.pipeline.checkpoint import load_checkpoint, save_checkpoint
from panotaichi.pipeline.runner import Runner, StageError, parse_fail_at
from panotaichi.io.scene_record import check_resume, scene_record, write_record
from panotaichi.pipeline.signals import Terminated, shielded
from panotaichi.pipeline.stages import (LiftingStage, MapClock, MappingStage, RecordingStage, SegmentationStage,
                                       TrackingStage, Trajectory, to_numpy)
from panotaichi.record.mcap_writer import McapRecorder
from panotaichi.record.parts import merge_parts, set_aside
from panotaichi.record.readback import has_footer
from panotaichi.record.rerun_recorder import RerunRecorder

RRD = "recording.rrd"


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


def _say(msg: str) -> None:
    tqdm.write(msg, file=sys.stderr)


def _check_writable(path: Path, what: str) -> None:
    """UserError unless a file can be created at `path` (its folder exists and takes writes)."""
    folder = path.parent if str(path.parent) else Path(".")
    probe = folder / f".{path.name}.write-test"
    try:
        if path.is_dir():
            raise UserError(f"{what}: is a folder, not a file", path)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"{what}: cannot write here ({e.strerror or e})", path) from None


def _make_run_dir(run_dir: Path) -> None:
    """Create the run folder; UserError (one line) when it cannot be made or written."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError("is a file, not a run folder: pass another --out", run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the run folder ({e.strerror or e})", run_dir) from None
    _check_writable(run_dir / "config.toml", "the run folder")


RUN_FILES = ("config.toml", "scene.json", "trajectory.txt", "checkpoint.pt", "map.ply", "metrics.json")
RUN_FOLDERS = ("renders", "panoptic", "panoptic_pred")


def _holds_a_run(run_dir: Path) -> bool:
    return any((run_dir / name).exists() for name in (RRD, "checkpoint.pt", "scene.json"))


def _clear_run(run_dir: Path) -> None:
    """Delete the files a run writes in run_dir (--force); anything else there stays."""
    if not _holds_a_run(run_dir):
        return
    try:
        for path in [*(run_dir / f for f in RUN_FILES), *run_dir.glob("recording*.rrd")]:
            path.unlink(missing_ok=True)
        for sub in RUN_FOLDERS:
            shutil.rmtree(run_dir / sub, ignore_errors=True)
    except OSError as e:
        raise UserError(f"--force: cannot delete the run there ({e.strerror or e})", run_dir) from None


def _resume_point(run_dir: Path) -> dict | None:
    """The checkpoint to continue from; None for a run killed before it wrote one, which then
    starts over in its folder (its partial recording is dropped: every frame is redone)."""
    if not (run_dir / "checkpoint.pt").exists() and (run_dir / "config.toml").is_file():
        _say(f"{run_dir}: the run stopped before its first checkpoint; starting it over from frame 0")
        (run_dir / RRD).unlink(missing_ok=True)
        return None
    return load_checkpoint(run_dir)


def _slice_after(cfg: Config, done: int) -> Config:
    """The reader options that start after the first `done` frames of the sliced sequence."""
    r = cfg.reader
    return replace(cfg, reader=replace(r, start=r.start + done * r.stride,
                                       max_frames=max(r.max_frames - done, 0) if r.max_frames else 0))


def _offset_frames(scene, offset: int):
    for f in scene:
        yield f.with_(index=f.index + offset) if offset else f


def run(scene_dir: str | Path, cfg: Config, run_dir: str | Path, *, resume: bool = False, evaluate: bool = False,
        core_factory=default_core, lifter_factory=default_lifter, labeler_factory=default_labeler,
        progress: bool = True, force: bool = False) -> dict:
    """Run SLAM on the scene into run_dir; returns metrics.json's contents.

    Raises StageError when a stage fails and KeyboardInterrupt on Ctrl-C, after writing what
    was done so far. `force` starts over in a folder that holds a run. `core_factory(cfg, intrinsics)` and `lifter_factory(cfg, intrinsics,
    categories, gmap) -> (lifter or None, reason)` and `labeler_factory(cfg)` (with
    `segment.segmenter` set) build the stage objects.
    """
    run_dir = Path(run_dir)
    fail_at = parse_fail_at(cfg.pipeline.fail_at)
    ck = None
    if resume and force:
        raise UserError("--resume continues a run and --force starts it over: pass one of them", run_dir)
    if resume:
        ck = _resume_point(run_dir)
    elif _holds_a_run(run_dir) and not force:
        raise UserError("holds a run already: pass --resume to continue it, --force to start it over, "
                        "or another --out", run_dir)
    segmenting = bool(cfg.segment.segmenter) and cfg.panoptic.enabled
    labeler = labeler_factory(cfg) if segmenting else None
    reads_labels = cfg.panoptic.enabled and not segmenting
    full = open_scene(scene_dir, cfg.reader, pseudo_labels=reads_labels)
    total, intrinsics, stored = len(full), full.intrinsics, full.stored
    categories = labeler.categories if segmenting else full.categories
    has_gt, has_labels = full.has_poses, full.has_pseudo_labels or segmenting
    record_of_scene = scene_record(full, scene_dir, categories)
    full.close()
    if ck is not None:
        check_resume(run_dir, record_of_scene)
    if cfg.record.mcap:
        _check_writable(Path(cfg.record.mcap), "--mcap")
    if force:
        _clear_run(run_dir)
    _make_run_dir(run_dir)
    rows = ck["rows"] if ck else []
    offset = rows[-1][0] + 1 if rows else 0
    if ck is not None and offset >= total:
        raise UserError(f"the run is complete already ({len(rows)} frames): nothing to resume", run_dir)

    core = core_factory(cfg, intrinsics)
    lifter, why = None, None
    if not cfg.panoptic.enabled:
        why = "panoptic lifting is off (--no-panoptic)"
    elif not has_labels:
        why = (f"the scene has no pseudo-labels ({Path(scene_dir) / 'panoptic_pred'}/); "
               f"--segment yolov5s-seg (or `panotaichi label`) makes them")
    else:
        lifter, why = lifter_factory(cfg, intrinsics, categories, core.gmap)
    if why:
        _say(f"geometry only: {why}")
    if ck:
        core.load_state_dict(ck["core"])
        if lifter is not None and ck["lifter"] is not None:
            lifter.load_state_dict(ck["lifter"])
    save_config(cfg, run_dir / "config.toml")
    write_record(run_dir, record_of_scene)

    if ck is not None:
        set_aside(run_dir, offset, ck["recording_id"])
    recorder = RerunRecorder(run_dir / RRD, intrinsics, categories, cfg.record,
                             recording_id=ck["recording_id"] if ck else None, has_gt=has_gt)
    trajectory = Trajectory(run_dir / "trajectory.txt", rows)
    recorder.restore_trajectory(trajectory.positions())
    mcap = McapRecorder(cfg.record.mcap, intrinsics) if cfg.record.mcap else None
    bar = tqdm(total=total, initial=offset, desc="stream", unit="frame", file=sys.stderr, disable=not progress,
               dynamic_ncols=True)
    record = RecordingStage(core, lifter, trajectory, recorder, mcap, cfg.record, bar)
    stop = threading.Event()
    # Sequential runs map frame t before tracking t+1 anyway; threaded ones wait only without overlap.
    clock = MapClock(stop) if not (cfg.pipeline.overlap or cfg.pipeline.sequential) else None
    stages = [TrackingStage(core, clock), MappingStage(core, clock),
              LiftingStage(lifter, cfg.pipeline.shed_lifting, cfg.pipeline.shed_max_run), record]
    labels_out = None
    if labeler is not None and lifter is not None:
        from panotaichi.segment.output import label_writer

        labels_out = label_writer(run_dir / "panoptic_pred", labeler, cfg.segment, force=False)
        stages.insert(0, SegmentationStage(labeler, stored, labels_out))
    skipped0 = ck["skipped"] if ck else 0
    scene = None

    def skipped() -> int:
        return skipped0 + (scene.skipped if scene is not None else 0)

    def checkpoint() -> None:
        recorder.flush()
        save_checkpoint(run_dir, core, lifter, trajectory.rows, recorder.recording_id, skipped())

    every = max(cfg.pipeline.checkpoint_every, 0)

    def due(f) -> bool:
        return every > 0 and (f.index + 1) % every == 0

    def barrier(f) -> bool:
        # Frame 1 is tracked only once frame 0 is mapped: the bare initialisation has no
        # silhouette above the tracking threshold to track against.
        return f.index == 0 or due(f)

    status, t0 = "complete", time.perf_counter()
    recorder.event(f"run {'resumed at frame ' + str(offset) if offset else 'started'}: {scene_dir}"
                   f"{' (' + why + ')' if why else ''}")
    try:
        if offset < total:
            scene = open_scene(scene_dir, _slice_after(cfg, offset).reader, pseudo_labels=reads_labels)
            scene.keep_stored_color = labels_out is not None
            Runner(_offset_frames(scene, offset), stages, sequential=cfg.pipeline.sequential,
                   queue_size=cfg.pipeline.queue_size,
                   barrier=barrier, on_barrier=lambda f: checkpoint() if due(f) else None,
                   fail_at=fail_at, stop=stop).run()
    except StageError as e:
        status = "failed"
        recorder.event(str(e), "error")
        raise
    except KeyboardInterrupt as e:
        status = "interrupted"
        recorder.event(f"interrupted ({e.signal_name if isinstance(e, Terminated) else 'Ctrl-C'})", "warning")
        raise
    except BaseException as e:  # e.g. the scene became unreadable before the stages started
        status = "failed"
        recorder.event(f"{type(e).__name__}: {e}", "error")
        raise
    finally:
        bar.close()
        if labels_out is not None:
            try:
                labels_out.close()
            except OSError as e:  # panoptic.json keeps the frames of its last flush
                _say(f"warning: could not write {labels_out.folder}: {e}")
        parts = _Parts(run_dir, cfg, scene_dir, core, lifter, trajectory, record, recorder, mcap, categories)
        outcome = _Outcome(status, time.perf_counter() - t0, offset, skipped(), evaluate and status == "complete")
        with shielded():
            metrics = _finish(parts, outcome, checkpoint, progress)
        if scene is not None:
            scene.close()
    if metrics.get("write_failures"):
        full = "the disk is full: " if metrics["disk_full"] else ""
        raise OutputError(f"{full}could not write {', '.join(metrics['write_failures'])}; the run folder is "
                          f"incomplete (free some space, then --resume {run_dir})", run_dir)
    return metrics


@dataclass(frozen=True)
class _Parts:
    """What a run has built, for `_finish` to write out."""

    run_dir: Path
    cfg: Config
    scene_dir: str | Path
    core: object
    lifter: object | None
    trajectory: Trajectory
    record: RecordingStage
    recorder: RerunRecorder
    mcap: McapRecorder | None
    categories: dict | None


@dataclass(frozen=True)
class _Outcome:
    """How this invocation of `run` went (a resumed run has one per resume)."""

    status: str  # complete | interrupted | failed
    seconds: float
    offset: int  # frames done before this invocation
    skipped: int  # bad frames passed over, since the run began
    evaluate: bool


def _finish(parts: _Parts, outcome: _Outcome, checkpoint, progress: bool) -> dict:
    """Everything that must reach the disk however the run ended; each step on its own. What
    could not be written is listed in metrics["write_failures"]."""
    run_dir, cfg, core, lifter, trajectory = parts.run_dir, parts.cfg, parts.core, parts.lifter, parts.trajectory
    recorder, status, seconds = parts.recorder, outcome.status, outcome.seconds
    failed: list[str] = []
    disk_full = False

    def attempt(what, fn):
        nonlocal disk_full
        try:
            fn()
        except Exception as e:  # one failed output must not cost the others
            _say(f"warning: could not write {what}: {type(e).__name__}: {e}")
            failed.append(what)
            # torch reports a full disk as a bare position mismatch: ask the file system too.
            disk_full = disk_full or getattr(e, "errno", None) == errno.ENOSPC or _low_on_space(run_dir)

    done = len(trajectory.rows) - outcome.offset
    attempt("the checkpoint", checkpoint)
    if trajectory.rows:
        attempt("map.ply", lambda: save_ply(core.gmap, run_dir / "map.ply"))
    if status == "complete" and trajectory.rows:
        attempt("the final renders", lambda: _final_outputs(run_dir, cfg, core, lifter, trajectory, parts.categories,
                                                           progress))
    per_stage = {st: float(np.mean(v)) for st, v in parts.record.seconds.items()}
    metrics = {
        "status": status,
        "frames": len(trajectory.rows),
        "frames_this_session": done,
        "skipped_frames": outcome.skipped,
        "seconds": seconds,
        "fps": done / seconds if seconds > 0 else None,
        "sequential": cfg.pipeline.sequential,
        "seconds_per_frame": per_stage,
        "gaussians": int(core.gmap.n),
        "panoptic": lifter is not None,
    }
    if parts.record.ate_cm is not None:
        metrics["ate_rmse_cm_online"] = parts.record.ate_cm
    if outcome.evaluate:
        def score():
            from panotaichi.eval.report import evaluate_run, json_ready

            metrics["eval"] = json_ready(evaluate_run(run_dir, parts.scene_dir, cfg.reader, cfg.eval, progress=progress))
        attempt("the evaluation", score)
    attempt("metrics.json", lambda: write_bytes(run_dir / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode()))
    recorder.event(f"run {status}: {len(trajectory.rows)} frames, {metrics['gaussians']} Gaussians")
    recorder.close()
    complete = has_footer(recorder.path)
    if recorder.warning:
        _say(f"warning: {recorder.warning}" + (f" (the file {recorder.path} is complete)" if complete else ""))
    if not complete:
        failed.append(f"{RRD} (cut short)")
    if parts.mcap is not None:
        attempt("the MCAP", parts.mcap.close)
    merge_warning = merge_parts(run_dir)
    if merge_warning:
        _say(f"warning: {merge_warning}")
    if failed:
        metrics["write_failures"] = failed
        metrics["disk_full"] = disk_full or _low_on_space(run_dir)
    return metrics


def _low_on_space(folder: Path, margin: int = 16 << 20) -> bool:
    try:
        return shutil.disk_usage(folder).free < margin
    except OSError:
        return False


def _final_outputs(run_dir, cfg, core, lifter, trajectory, categories, progress) -> None:
    """Render the final map at every evaluated frame's estimated pose: renders/ and panoptic/."""
    every = max(cfg.eval.eval_every, 1)
    picks = [r for r in trajectory.rows if r[0] % every == 0]
    writer = PanopticWriter(run_dir / "panoptic", categories, flush_every=25) if lifter is not None else None
    for index, name, _, pose in tqdm(picks, desc="final renders", unit="frame", file=sys.stderr,
                                     disable=not progress, leave=False):
        out = core.render(pose, layers="color")
        write_render(run_dir, name, np.clip(to_numpy(out.color), 0, 1), to_numpy(out.depth))
        if writer is not None:
            ids, segments = lifter.render_panoptic(pose)
            writer.write(name, ids, segments, image_id=index)
    if writer is not None:
        writer.close()
