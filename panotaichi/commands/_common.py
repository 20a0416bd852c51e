"""Options shared by several subcommands: backend, reader slicing and resizing, config."""

from __future__ import annotations

import argparse

from panotaichi.backend import ARCHES
from panotaichi.config import Config, load_config, parse_set


def add_backend_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--arch",
        choices=ARCHES,
        default=None,
        help="Taichi backend: auto = CUDA when Taichi finds an NVIDIA GPU, else the CPU; "
        "vulkan only when asked for (default: auto)",
    )
    p.add_argument("--threads", type=int, default=None, help="CPU threads for Taichi (default: all cores)")


def add_reader_options(p: argparse.ArgumentParser, resize: bool = True) -> None:
    """Layout and slicing options; with `resize`, also --size and --scale."""
    g = p.add_argument_group("reader")
    g.add_argument(
        "--format",
        default=None,
        choices=["auto", "replica", "tum", "7scenes", "scannet", "mcap"],
        help="force a scene layout instead of detecting it (default: auto)",
    )
    g.add_argument("--start", type=int, default=None, help="first frame to use (default: 0)")
    g.add_argument("--stride", type=int, default=None, help="use every STRIDE-th frame (default: 1)")
    g.add_argument("--max-frames", type=int, default=None, help="stop after this many frames (default: all)")
    g.add_argument(
        "--skip-bad-frames",
        action="store_true",
        default=None,
        help="skip (and count) corrupt frames with a warning instead of stopping",
    )
    if resize:
        g.add_argument(
            "--size",
            default=None,
            metavar="WxH",
            help="resize frames to WxH (intrinsics scaled to match; depth nearest-neighbour)",
        )
        g.add_argument("--scale", type=float, default=None, help="resize frames by this factor instead of --size")


def add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, metavar="FILE", help="TOML file of config overrides")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field, e.g. --set tracking.iterations=100 (repeatable)",
    )


def config_from_args(args: argparse.Namespace, preset: str | None = None, budget: str = "paper") -> Config:
    """Build the Config from --config, --set and the dedicated options that are present."""
    over = parse_set(getattr(args, "set", []) or [])
    dedicated = {
        "backend": {"arch": getattr(args, "arch", None), "threads": getattr(args, "threads", None)},
        "reader": {
            "format": getattr(args, "format", None),
            "start": getattr(args, "start", None),
            "stride": getattr(args, "stride", None),
            "max_frames": getattr(args, "max_frames", None),
            "size": getattr(args, "size", None),
            "scale": getattr(args, "scale", None),
            "skip_bad_frames": getattr(args, "skip_bad_frames", None),
        },
    }
    for sec, values in dedicated.items():
        for k, v in values.items():
            if v is not None:
                over.setdefault(sec, {})[k] = v
    return load_config(getattr(args, "config", None), preset=preset, overrides=over, budget=budget)
