"""`panotaichi synth OUT_DIR`: render a procedural indoor RGB-D scene with panoptic labels."""

from __future__ import annotations

import argparse
from dataclasses import replace

from panotaichi.config import SynthConfig, load_config, parse_set


def add_parser(sub: argparse._SubParsersAction) -> None:
    d = SynthConfig()
    p = sub.add_parser(
        "synth",
        help="render a synthetic indoor RGB-D scene with panoptic ground truth and "
        "noisy pseudo-labels (Replica layout)",
        description="Render a procedural room along a hand-held-like camera path into OUT_DIR in "
        "the Replica (NICE-SLAM) layout, with panoptic_gt/ (scene-consistent ids) and "
        "panoptic_pred/ (pseudo-labels with the errors of a 2D model). The same "
        "arguments give the same bytes.",
    )
    p.add_argument("out_dir", metavar="OUT_DIR")
    p.add_argument("--seed", type=int, default=None, help=f"scene and noise seed (default: {d.seed})")
    p.add_argument("--frames", type=int, default=None, help=f"number of frames (default: {d.frames})")
    p.add_argument("--size", default=None, metavar="WxH", help=f"image size (default: {d.size})")
    p.add_argument(
        "--noise",
        type=float,
        default=None,
        help=f"scale of every pseudo-label error rate; 0 = ground truth up to ids (default: {d.noise})",
    )
    p.add_argument("--config", default=None, metavar="FILE", help="TOML file; its [synth] table sets the noise rates")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="synth.FIELD=VALUE",
        help="override one field of [synth], e.g. --set synth.merge=0.5 (repeatable)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the scene files in a non-empty OUT_DIR (default: refuse)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from panotaichi.synth.generate import synth_scene

    cfg = load_config(args.config, overrides=parse_set(args.set)).synth
    given = {k: getattr(args, k) for k in ("seed", "frames", "size", "noise") if getattr(args, k) is not None}
    out = synth_scene(args.out_dir, replace(cfg, **given), overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
