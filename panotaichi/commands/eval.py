"""`panotaichi eval RUN_DIR SCENE_DIR` / `panotaichi eval --labels-only SCENE_DIR`: score results."""

from __future__ import annotations

import argparse
import json

from panotaichi.commands._common import add_config_options, add_reader_options, config_from_args
from panotaichi.config import apply_overrides
from panotaichi.errors import UserError

USAGE = """panotaichi eval [options] RUN_DIR SCENE_DIR
       panotaichi eval [options] --labels-only SCENE_DIR"""

DESCRIPTION = """\
Score a run folder against the ground truth of the scene it was made from: ATE RMSE (cm, after an
SE(3) Umeyama alignment, and unaligned) from RUN_DIR/trajectory.txt; mIoU, PQ/SQ/RQ (per frame,
the COCO way), scene-level PQ (ids must agree across frames) and cross-view id consistency from
RUN_DIR/panoptic/; PSNR, SSIM and depth L1 from RUN_DIR/renders/<frame>.png and
<frame>.depth.png when the run wrote them. Only the metrics whose inputs exist are printed.

With --labels-only there is no run: the scene's own pseudo-labels (SCENE_DIR/panoptic_pred/) are
scored against SCENE_DIR/panoptic_gt/, so that a map's gain over its 2D input is one command.
The scene is read at the size of the run's outputs unless --size/--scale says otherwise.
Strict JSON has no infinity: the PSNR of identical images (inf) is written as null."""


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="score a run (or a scene's pseudo-labels) against ground truth",
        usage=USAGE,
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="RUN_DIR SCENE_DIR",
        help="the run folder and the scene folder (only SCENE_DIR with --labels-only)",
    )
    p.add_argument(
        "--labels-only",
        action="store_true",
        help="score the scene's panoptic_pred/ against its panoptic_gt/; takes only SCENE_DIR",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--per-class", action="store_true", help="also list IoU and PQ/SQ/RQ of every class")
    p.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="N",
        help="score labels and renders of every N-th frame only (default: every frame)",
    )
    add_reader_options(p)
    add_config_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from panotaichi.eval.report import evaluate_labels, evaluate_run, format_table, json_ready

    want = 1 if args.labels_only else 2
    if len(args.paths) != want:
        got = " ".join(args.paths)
        raise UserError(
            f"expected {'SCENE_DIR' if args.labels_only else 'RUN_DIR SCENE_DIR'}"
            f"{' with --labels-only' if args.labels_only else ''}, got {len(args.paths)} path(s): {got}"
        )
    cfg = config_from_args(args)
    if args.eval_every is not None:
        cfg = apply_overrides(cfg, {"eval": {"eval_every": args.eval_every}}, "--eval-every")
    if args.labels_only:
        scores = evaluate_labels(args.paths[0], "pred", cfg.reader, cfg.eval, per_class=args.per_class)
    else:
        scores = evaluate_run(args.paths[0], args.paths[1], cfg.reader, cfg.eval, per_class=args.per_class)
    print(json.dumps(json_ready(scores)) if args.json else format_table(scores))
    return 0
