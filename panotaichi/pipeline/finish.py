"""How a run ends: everything that must reach the disk however it ended, each step on its own."""

from __future__ import annotations

import errno
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from panotaichi.atomic import write_bytes
from panotaichi.eval.report import write_render
from panotaichi.io.labels import PanopticWriter
from panotaichi.map import save_ply
from panotaichi.pipeline.folder import RRD, low_on_space, say
from panotaichi.pipeline.stages import to_numpy
from panotaichi.record.parts import merge_parts
from panotaichi.record.readback import has_footer

if TYPE_CHECKING:
    from panotaichi.pipeline.run import RunContext


@dataclass(frozen=True)
class Outcome:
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


def _final_lifting(core, lifter, cfg, progress: bool) -> dict:
    """Lifting's last pass over every keyframe (`PanopticLifter.refine`), before the checkpoint and
    the final renders; its steps and seconds for metrics.json. A failure costs only the pass."""
    start = time.perf_counter()
    if progress and cfg.panoptic.final_passes:
        say(f"last lifting pass: {len(core.keyframes.views)} keyframes x {cfg.panoptic.final_passes}")
    try:
        steps = lifter.refine([(v.frame, v.c2w) for v in core.keyframes.views])
    except Exception as e:
        say(f"warning: the final lifting pass failed ({type(e).__name__}: {e}); the map is kept as streamed")
        return {}
    return {"final_lifting_steps": steps, "final_lifting_seconds": time.perf_counter() - start}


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


def finish_run(ctx: RunContext, outcome: Outcome) -> dict:
    """Everything that must reach the disk however the run ended; each step on its own. What
    could not be written is listed in metrics["write_failures"]."""
    out = _Attempts(ctx.start.run_dir)
    run_dir, cfg, rows = ctx.start.run_dir, ctx.start.cfg, ctx.trajectory.rows
    done = outcome.status == "complete" and bool(rows)
    refined = _final_lifting(ctx.core, ctx.lifter, cfg, ctx.progress) if done and ctx.lifter is not None else {}
    out.attempt("the checkpoint", ctx.checkpoint)
    if rows:
        out.attempt("map.ply", lambda: save_ply(ctx.core.gmap, run_dir / "map.ply"))
    if done:
        out.attempt(
            "the final renders",
            lambda: _final_outputs(
                run_dir, cfg, ctx.core, ctx.lifter, ctx.trajectory, ctx.facts.categories, ctx.progress
            ),
        )
    metrics = {**_metrics(ctx, outcome), **refined}
    if outcome.evaluate:

        def score():
            from panotaichi.eval.report import evaluate_run, json_ready

            metrics["eval"] = json_ready(
                evaluate_run(run_dir, ctx.facts.scene_dir, cfg.reader, cfg.eval, progress=ctx.progress)
            )

        out.attempt("the evaluation", score)
    out.attempt(
        "metrics.json",
        lambda: write_bytes(run_dir / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode()),
    )
    _close_recordings(ctx, outcome.status, metrics, out)
    if out.failed:
        metrics["write_failures"] = out.failed
        metrics["disk_full"] = out.disk_full or low_on_space(run_dir)
    return metrics


def _metrics(ctx: RunContext, outcome: Outcome) -> dict:
    rows, record = ctx.trajectory.rows, ctx.record
    done, seconds = len(rows) - outcome.offset, outcome.seconds
    metrics = {
        "status": outcome.status,
        "frames": len(rows),
        "frames_this_session": done,
        "skipped_frames": outcome.skipped,
        "seconds": seconds,
        "fps": done / seconds if seconds > 0 else None,
        "sequential": ctx.start.cfg.pipeline.sequential,
        "seconds_per_frame": {st: float(np.mean(v)) for st, v in record.seconds.items()},
        "gaussians": int(ctx.core.gmap.n),
        "panoptic": ctx.lifter is not None,
    }
    if record.starts:  # how often odometry gave tracking its start, and constant velocity stood in
        metrics["tracking_starts"] = dict(sorted(record.starts.items()))
    if record.ate_cm is not None:
        metrics["ate_rmse_cm_online"] = record.ate_cm
    return metrics


def _close_recordings(ctx: RunContext, status: str, metrics: dict, out: _Attempts) -> None:
    recorder = ctx.recorder
    recorder.event(f"run {status}: {len(ctx.trajectory.rows)} frames, {metrics['gaussians']} Gaussians")
    recorder.close()
    complete = has_footer(recorder.path)
    if recorder.warning:
        say(f"warning: {recorder.warning}" + (f" (the file {recorder.path} is complete)" if complete else ""))
    if not complete:
        out.failed.append(f"{RRD} (cut short)")
    if ctx.mcap is not None:
        out.attempt("the MCAP", ctx.mcap.close)
    merge_warning = merge_parts(ctx.start.run_dir)
    if merge_warning:
        say(f"warning: {merge_warning}")
