"""`panotaichi stream DATASET_DIR`: online SLAM over a scene, streamed to Rerun, into a run folder."""

from __future__ import annotations

import argparse
import errno
import logging
import sys
import time
import traceback
from pathlib import Path

from panotaichi.commands._common import add_backend_options, add_config_options, add_reader_options, config_from_args
from panotaichi.config import BUDGETS, Config, apply_overrides
from panotaichi.errors import UserError

DESCRIPTION = """\
Run panoptic RGB-D Gaussian SLAM over a scene (any layout `panotaichi info` knows, or an MCAP
bag) and write the run folder:

  RUN/recording.rrd   every frame's input, renders, segmentation, camera pose, metrics
                      (open it with `rerun RUN/recording.rrd`)
  RUN/trajectory.txt  estimated camera-to-world poses (TUM format), kept up to date
  RUN/map.ply         the Gaussian map (3D Gaussian Splatting PLY layout)
  RUN/renders/        the final map rendered at the evaluated frames (colour + depth PNG)
  RUN/panoptic/       the final map's panoptic labels at the same frames (COCO panoptic)
  RUN/metrics.json    seconds per stage and frame, frames/s, Gaussians, how often tracking
                      started from odometry / constant velocity (+ scores with --eval)
  RUN/config.toml     the full configuration, reusable with --config
  RUN/scene.json      which scene the run was made on (--resume and eval check it)
  RUN/panoptic_pred/  with --segment: the segmenter's 2D labels (as `panotaichi label` writes)
  RUN/checkpoint.pt   map + lifter state for --resume

Tracking, mapping, panoptic lifting and recording run as threads joined by bounded queues
(tracking of frame t+1 overlaps mapping of frame t). A failing stage or Ctrl-C stops every
stage; the trajectory so far, a checkpoint and a complete .rrd are written before exiting
(exit code 130 for Ctrl-C, 143 for SIGTERM, which timeout, docker stop and SLURM send,
129 for SIGHUP).
Scenes without pseudo-labels (panoptic_pred/) run geometry only, unless --segment labels the
frames as they stream (a segmentation stage before tracking).

Configuration: defaults < the dataset preset (the detected layout) < --config FILE < --set and
the options below. Every field is listed in a run's config.toml; those of the pipeline:
pipeline.queue_size (frames between two stages), pipeline.checkpoint_every (frames),
pipeline.overlap (false: tracking waits for the previous frame's mapping), record.map_points_every,
record.map_points_max, record.jpeg_quality."""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "stream",
        help="run SLAM on a scene, streaming to Rerun, into a run folder",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", metavar="DATASET_DIR", help="scene folder (or .mcap file) to run on")
    p.add_argument(
        "--out", metavar="RUN", default=None, help="run folder to write (default: recordings/<scene>-<YYYYmmdd-HHMMSS>)"
    )
    p.add_argument(
        "--resume",
        metavar="RUN",
        default=None,
        help="continue the run in RUN from its last checkpoint (its config.toml is the base config; "
        "the trajectory continues)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="with --out: start over in a folder that holds a run, deleting that run's files "
        "(nothing else in the folder)",
    )
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="also open a live Rerun viewer")
    viewer.add_argument(
        "--connect",
        nargs="?",
        const="127.0.0.1:9876",
        default=None,
        metavar="ADDR",
        help="also stream to a running Rerun viewer at ADDR (host:port or a rerun+http:// URL; default 127.0.0.1:9876)",
    )
    p.add_argument(
        "--mcap",
        metavar="FILE",
        default=None,
        help="also write an MCAP with Foxglove schemas (images, calibration, poses, transforms)",
    )
    p.add_argument(
        "--eval",
        action="store_true",
        help="score the run against the scene's ground truth at the end (merged into metrics.json)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_run_options(p)
    p.set_defaults(func=run)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of how a run is made, which `panotaichi batch` passes on to each scene's stream."""
    p.add_argument(
        "--gt-poses",
        action="store_true",
        help="map at the dataset's ground-truth poses instead of tracking (tracking.use_gt_poses)",
    )
    p.add_argument(
        "--no-panoptic",
        action="store_true",
        help="geometry only: no panoptic lifting even when the scene has pseudo-labels",
    )
    p.add_argument(
        "--segment",
        metavar="NAME",
        default=None,
        help="label each frame with a 2D segmenter as it streams (yolov7-seg, yolov5s-seg from the "
        "labels extra, or module:attribute) instead of reading panoptic_pred/; the labels are "
        "also written to RUN/panoptic_pred/",
    )
    p.add_argument(
        "--stuff",
        choices=["geometry", "none", "auto"],
        default=None,
        help="with --segment: floor / wall / ceiling from the depth image (auto, the default: with a "
        "built-in segmenter)",
    )
    p.add_argument(
        "--sequential",
        action="store_true",
        help="run the same stages one after another in one thread (debugging, determinism)",
    )
    p.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="N",
        help="render panoptic/ and renders/ (and score) every N-th frame only (default: every frame)",
    )
    p.add_argument(
        "--budget",
        choices=BUDGETS,
        default="auto",
        help="iterations and frame size: cpu (frames at most 320 px wide, a quarter to a sixth of "
        "SplaTAM's iterations, the map's renders recorded every 5th frame) or paper (the "
        "dataset preset's, SplaTAM's); auto: cpu when Taichi runs on the CPU (default: auto). "
        "--config and --set apply on top",
    )
    add_backend_options(p)
    add_reader_options(p)
    add_config_options(p)


def build_config(args: argparse.Namespace, budget: str = "paper") -> Config:
    """The run's Config from the preset of the detected layout, the budget, --config / --set and
    the options."""
    from panotaichi.io import detect_layout

    if args.resume and not args.config:
        args.config = str(Path(args.resume) / "config.toml")
        if not any(item.startswith("pipeline.fail_at=") for item in args.set):
            args.set = [*args.set, "pipeline.fail_at="]  # the test hook of the first session stays there
    preset = args.format if args.format not in (None, "auto") else detect_layout(args.dataset)
    cfg = config_from_args(args, preset=preset, budget=budget)
    over: dict[str, dict] = {}
    if args.gt_poses:
        over.setdefault("tracking", {})["use_gt_poses"] = True
    if args.no_panoptic:
        over.setdefault("panoptic", {})["enabled"] = False
    if args.sequential:
        over.setdefault("pipeline", {})["sequential"] = True
    if args.segment is not None:
        over.setdefault("segment", {})["segmenter"] = args.segment
    if args.stuff is not None:
        over.setdefault("segment", {})["stuff"] = args.stuff
    if args.spawn:
        over.setdefault("record", {})["spawn"] = True
    if args.connect is not None:
        over.setdefault("record", {})["connect"] = args.connect
    if args.mcap:
        over.setdefault("record", {})["mcap"] = args.mcap
    if args.eval_every is not None:
        over.setdefault("eval", {})["eval_every"] = args.eval_every
    return apply_overrides(cfg, over, "command line") if over else cfg


def budget_line(budget: str, cfg: Config, args: argparse.Namespace, native) -> str:
    """One line: the budget the run uses, what that means for the scene's camera `native`
    (Intrinsics as stored), and how to change it."""
    from panotaichi.io.scene import output_size

    size = "x".join(map(str, output_size(native, cfg.reader)))
    t, m = cfg.tracking, cfg.mapping
    chosen = "chosen for the CPU" if args.budget == "auto" and budget == "cpu" else "asked for"
    other = "--budget paper for the paper's" if budget == "cpu" else "--budget cpu for two cores"
    start = " (from RGB-D odometry)" if t.init == "odometry" and not t.use_gt_poses else ""
    return (
        f"budget {budget} ({chosen}): {size} frames, {t.iterations} tracking{start} / {m.iterations} mapping "
        f"iterations per frame; {other}, --size / --config / --set to tune"
    )


def default_run_dir(dataset: str) -> Path:
    name = Path(dataset).resolve().name.removesuffix(".mcap") or "scene"
    return Path("recordings") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def run(args: argparse.Namespace) -> int:
    from panotaichi.io import open_scene

    # Warnings (skipped frames, ...) go to stderr as well as to the recording's event log.
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    cfg = build_config(args)
    run_dir = Path(args.resume) if args.resume else Path(args.out) if args.out else default_run_dir(args.dataset)
    # Bad input fails here, in a moment, not after Taichi's start-up.
    with open_scene(args.dataset, cfg.reader, pseudo_labels=cfg.panoptic.enabled and not cfg.segment.segmenter) as s:
        s.check_poses()
        native = s.native_intrinsics
    from panotaichi import backend
    from panotaichi.pipeline import StageError
    from panotaichi.pipeline import run as run_pipeline
    from panotaichi.pipeline.signals import Terminated, sigterm_as_interrupt

    b = cfg.backend
    info = backend.init(
        arch=b.arch,
        threads=b.threads or None,
        offline_cache=b.offline_cache,
        torch_threads=b.torch_threads,
        pin_workers=b.pin_workers,
    )
    print(
        f"panotaichi stream: {args.dataset} -> {run_dir} (Taichi on {info.arch}: {info.device}; "
        f"{'sequential' if cfg.pipeline.sequential else 'threaded'})",
        file=sys.stderr,
    )
    if not args.resume:  # a resumed run keeps the settings in its config.toml
        budget = args.budget if args.budget != "auto" else ("cpu" if info.arch == "cpu" else "paper")
        cfg = build_config(args, budget)
        print(budget_line(budget, cfg, args, native), file=sys.stderr)
    try:
        with sigterm_as_interrupt():
            metrics = run_pipeline(
                args.dataset,
                cfg,
                run_dir,
                resume=bool(args.resume),
                evaluate=args.eval,
                progress=not args.no_progress,
                force=args.force,
            )
    except StageError as e:
        if isinstance(e.error, UserError):
            raise e.error from None  # a user error raised inside a stage: one line, no traceback
        if isinstance(e.error, OSError) and e.error.errno == errno.ENOSPC:
            print(
                f"panotaichi stream: error: the disk is full ({e}); what was done so far is in {run_dir} "
                f"(free some space, then --resume {run_dir})",
                file=sys.stderr,
            )
            return 1
        traceback.print_exception(e.error, file=sys.stderr)
        print(f"panotaichi stream: error: {e}\n  what was done so far is in {run_dir}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        what = f"terminated ({e.signal_name})" if isinstance(e, Terminated) else "interrupted"
        print(
            f"panotaichi stream: {what}; what was done so far is in {run_dir} (continue with --resume {run_dir})",
            file=sys.stderr,
        )
        return e.exit_code if isinstance(e, Terminated) else 130
    print(summary(run_dir, metrics))
    return 0


def summary(run_dir: Path, metrics: dict) -> str:
    lines = [
        f"run folder: {run_dir}",
        f"  {metrics['frames']} frames, {metrics['fps']:.2f} frames/s, {metrics['gaussians']} Gaussians"
        if metrics.get("fps")
        else f"  {metrics['frames']} frames, {metrics['gaussians']} Gaussians",
        f"  recording: {run_dir / 'recording.rrd'} (rerun {run_dir / 'recording.rrd'})",
    ]
    if metrics.get("skipped_frames"):
        lines.insert(2, f"  {metrics['skipped_frames']} bad frames skipped (--skip-bad-frames)")
    scores = metrics.get("eval")
    if scores:
        from panotaichi.eval.report import format_table

        lines.append(format_table(scores))
    return "\n".join(lines)
