"""`panotaichi demo`: a small synthetic scene (made once, cached) and a real `stream --eval` on it."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from panotaichi.backend import ARCHES

DEFAULT_SCENE = Path("recordings") / "demo-scene"
# Fewer iterations than the replica preset so that the demo ends in a few minutes on 2 CPU cores.
DEMO_SETTINGS = (
    "tracking.iterations=20",
    "mapping.iterations=20",
    "panoptic.iterations=20",
    "panoptic.warmup_iterations=40",
)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="make a small synthetic scene and run SLAM with panoptic lifting on it",
        description="Make a small synthetic RGB-D scene with panoptic labels (`panotaichi synth`, cached in "
        f"{DEFAULT_SCENE}/), run `panotaichi stream --eval` on it, and print where the run folder "
        "and its recording are and the scores. Demo settings: "
        + " ".join(DEMO_SETTINGS)
        + " (later --set options win).",
    )
    p.add_argument(
        "--scene",
        default=str(DEFAULT_SCENE),
        metavar="DIR",
        help=f"where the demo scene is cached (default: {DEFAULT_SCENE})",
    )
    p.add_argument("--frames", type=int, default=60, help="frames of the demo scene (default: 60)")
    p.add_argument("--size", default="160x120", metavar="WxH", help="image size of the demo scene (default: 160x120)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default: 0)")
    p.add_argument("--out", default=None, metavar="RUN", help="run folder (default: recordings/demo-<YYYYmmdd-HHMMSS>)")
    p.add_argument("--arch", default=None, choices=ARCHES, help="Taichi backend (default: auto)")
    p.add_argument("--sequential", action="store_true", help="run the stages in one thread")
    p.add_argument("--spawn", action="store_true", help="also open a live Rerun viewer")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a config field of the run (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def demo_scene(folder: Path, frames: int, size: str, seed: int, progress: bool) -> Path:
    """The cached demo scene; made (into a temporary folder, then renamed) when absent or different."""
    from panotaichi.config import SynthConfig
    from panotaichi.synth.generate import synth_scene

    stamp = {"frames": frames, "size": size, "seed": seed}
    marker = folder / "demo.json"
    if marker.is_file() and json.loads(marker.read_text()) == stamp:
        print(f"demo scene: {folder} (cached)", file=sys.stderr)
        return folder
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"demo scene: making {frames} frames at {size} in {folder}", file=sys.stderr)
    synth_scene(tmp, SynthConfig(seed=seed, frames=frames, size=size), progress=progress)
    (tmp / "demo.json").write_text(json.dumps(stamp) + "\n")
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)
    return folder


def run(args: argparse.Namespace) -> int:
    from panotaichi.cli import build_parser

    scene = demo_scene(Path(args.scene), args.frames, args.size, args.seed, not args.no_progress)
    out = Path(args.out) if args.out else Path("recordings") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    argv = ["stream", str(scene), "--out", str(out), "--eval"]
    for item in (*DEMO_SETTINGS, *args.set):
        argv += ["--set", item]
    argv += [
        flag
        for flag, on in (
            ("--sequential", args.sequential),
            ("--spawn", args.spawn),
            ("--no-progress", args.no_progress),
        )
        if on
    ]
    if args.arch:
        argv += ["--arch", args.arch]
    stream_args = build_parser().parse_args(argv)
    rc = stream_args.func(stream_args)
    if rc == 0:
        print(
            f"\ndemo done. Open the recording:  rerun {out / 'recording.rrd'}\n"
            f"score it again:  panotaichi eval {out} {scene}"
        )
    return rc
