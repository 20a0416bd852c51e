"""How a run starts: the folder checks, the checkpoint it resumes, what it must know of its scene."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from panotaichi.config import Config
from panotaichi.errors import UserError
from panotaichi.io import open_scene
from panotaichi.io.scene_record import check_resume, scene_record
from panotaichi.pipeline.folder import check_writable, clear_run, holds_a_run, make_run_dir, resume_point
from panotaichi.pipeline.runner import parse_fail_at


def slice_after(cfg: Config, done: int) -> Config:
    """The reader options that start after the first `done` frames of the sliced sequence."""
    r = cfg.reader
    return replace(
        cfg,
        reader=replace(
            r, start=r.start + done * r.stride, max_frames=max(r.max_frames - done, 0) if r.max_frames else 0
        ),
    )


def offset_frames(scene, offset: int):
    for f in scene:
        yield f.with_(index=f.index + offset) if offset else f


@dataclass(frozen=True)
class RunStart:
    """Where a run starts: its folder, its settings, the checkpoint it resumes (or None)."""

    run_dir: Path
    cfg: Config
    force: bool
    ck: dict | None

    @staticmethod
    def check(run_dir: Path, cfg: Config, resume: bool, force: bool) -> "RunStart":
        parse_fail_at(cfg.pipeline.fail_at)  # a bad test hook fails before anything is written
        if resume and force:
            raise UserError("--resume continues a run and --force starts it over: pass one of them", run_dir)
        if not resume and holds_a_run(run_dir) and not force:
            raise UserError(
                "holds a run already: pass --resume to continue it, --force to start it over, or another --out", run_dir
            )
        return RunStart(run_dir, cfg, force, resume_point(run_dir) if resume else None)

    @property
    def rows(self) -> list:
        return self.ck["rows"] if self.ck else []

    @property
    def offset(self) -> int:
        """Frames done before this invocation."""
        return self.rows[-1][0] + 1 if self.rows else 0


@dataclass(frozen=True)
class SceneFacts:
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
    def read(scene_dir, cfg: Config, labeler_factory) -> "SceneFacts":
        segmenting = bool(cfg.segment.segmenter) and cfg.panoptic.enabled
        labeler = labeler_factory(cfg) if segmenting else None
        reads_labels = cfg.panoptic.enabled and not segmenting
        full = open_scene(scene_dir, cfg.reader, pseudo_labels=reads_labels)
        categories = labeler.categories if segmenting else full.categories
        try:
            return SceneFacts(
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


def prepare_folder(start: RunStart, facts: SceneFacts) -> None:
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


def make_lifter(cfg: Config, facts: SceneFacts, core, lifter_factory):
    """(the lifter or None, why there is none or None)."""
    if not cfg.panoptic.enabled:
        return None, "panoptic lifting is off (--no-panoptic)"
    if not facts.has_labels:
        return None, (
            f"the scene has no pseudo-labels ({Path(facts.scene_dir) / 'panoptic_pred'}/); "
            f"--segment yolov5s-seg (or `panotaichi label`) makes them"
        )
    return lifter_factory(cfg, facts.intrinsics, facts.categories, core.gmap)
