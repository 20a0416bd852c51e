"""`panotaichi info SCENE [--json]`: what a scene folder (or .mcap file) holds."""

from __future__ import annotations

import argparse
import json

from panotaichi.commands._common import add_config_options, add_reader_options, config_from_args
from panotaichi.io import open_scene


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help="describe a scene: layout, frames, camera, depth, labels",
        description="Print the detected layout, frame count, resolution, intrinsics, "
        "depth range and which poses and labels a scene has.",
    )
    p.add_argument("scene", metavar="SCENE", help="scene folder or .mcap file")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    add_reader_options(p)
    add_config_options(p)
    p.set_defaults(func=run)


def describe(scene) -> dict:
    """The facts `info` prints, as a JSON-ready dict."""
    K = scene.intrinsics
    depth = scene.depth_range()
    poses = scene.check_poses()
    return {
        "scene": str(scene.root),
        "layout": scene.layout,
        "frames": len(scene),
        "frames_in_scene": scene.native_frames,
        "width": K.width,
        "height": K.height,
        "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
        "depth_range_m": None if depth is None else [round(depth[0], 4), round(depth[1], 4)],
        "poses": scene.has_poses,
        "poses_lost": poses.lost,
        "poses_broken": poses.broken,
        "pseudo_labels": scene.has_pseudo_labels,
        "gt_labels": scene.has_gt_labels,
        "categories": None if scene.categories is None else len(scene.categories),
        "details": scene.details,
    }


def _pose_notes(d: dict) -> str:
    notes = [f"{d['poses_lost']} frames lost (NaN/inf: not scored)"] if d["poses_lost"] else []
    if d["poses_broken"]:
        notes.append(f"{d['poses_broken']} broken (skipped)")
    return f" ({'; '.join(notes)})" if notes else ""


def _yes(b: bool) -> str:
    return "yes" if b else "no"


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args).reader
    with open_scene(args.scene, cfg) as scene:
        d = describe(scene)
    if args.json:
        print(json.dumps(d))
        return 0
    K = d["intrinsics"]
    dr = d["depth_range_m"]
    frames = f"{d['frames']}" + (f" (of {d['frames_in_scene']})" if d["frames"] != d["frames_in_scene"] else "")
    rows = [
        ("scene", d["scene"]),
        ("layout", d["layout"]),
        ("frames", frames),
        ("resolution", f"{d['width']}x{d['height']}"),
        ("intrinsics", f"fx={K['fx']:.3f} fy={K['fy']:.3f} cx={K['cx']:.3f} cy={K['cy']:.3f}"),
        ("depth range", "no valid depth in the sampled frames" if dr is None else f"{dr[0]:.3f} - {dr[1]:.3f} m"),
        ("poses", _yes(d["poses"]) + _pose_notes(d)),
        ("pseudo-labels", _yes(d["pseudo_labels"])),
        ("gt labels", _yes(d["gt_labels"])),
        ("categories", "none" if d["categories"] is None else str(d["categories"])),
    ]
    rows += list(d["details"].items())
    for k, v in rows:
        print(f"{k:<14}{v}")
    return 0
