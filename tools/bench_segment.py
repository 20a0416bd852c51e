"""Seconds per frame of the built-in segmenters, on real frames, at a few image and model sizes.

    .venv/bin/python tools/bench_segment.py [--scene DIR] [--frames 8] [--threads 2]

For each model and each IMAGExMODEL case (an image of WxH pixels fed at a model input whose longer
side is MODEL px), runs the segmenter on `--frames` frames spread over the scene after one warm-up
call and prints the median, min and max seconds per frame, plus the mean number of segments.
Times the whole `segment()` call (letterbox, network, suppression, mask decoding, painting).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from panotaichi.config import ReaderConfig, SegmentConfig  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402
from panotaichi.segment import BUILTIN, make_segmenter  # noqa: E402

DEFAULT_SCENE = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"
CASES = ("640x480@640", "320x240@320", "320x240@640")


def parse_case(text: str) -> tuple[int, int, int]:
    size, _, model = text.partition("@")
    w, _, h = size.partition("x")
    return int(w), int(h), int(model)


def frames(scene_dir: Path, n: int) -> list[np.ndarray]:
    with open_scene(scene_dir, ReaderConfig(prefetch=0), pseudo_labels=False) as scene:
        scene.keep_stored_color = True
        picks = np.linspace(0, len(scene) - 1, n).round().astype(int)
        return [scene.frame(int(i)).stored_color for i in picks]


def bench(model: str, images: list[np.ndarray], case: str) -> dict:
    w, h, size = parse_case(case)
    seg = make_segmenter(replace(SegmentConfig(), segmenter=model, image_size=size))
    batch = [cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) if im.shape[:2] != (h, w) else im for im in images]
    seg.segment(batch[0])  # warm-up: the first call allocates the network's buffers
    seconds, segments = [], []
    for im in batch:
        t0 = time.perf_counter()
        lab = seg.segment(im)
        seconds.append(time.perf_counter() - t0)
        segments.append(len(lab.segments))
    return {
        "median": statistics.median(seconds),
        "min": min(seconds),
        "max": max(seconds),
        "segments": float(np.mean(segments)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=DEFAULT_SCENE, help="scene whose stored colour images to use")
    ap.add_argument("--frames", type=int, default=8, help="frames timed per case (default 8)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all cores)")
    ap.add_argument("--models", nargs="+", default=list(BUILTIN), choices=BUILTIN)
    ap.add_argument("--cases", nargs="+", default=list(CASES), help=f"IMAGE@MODEL sizes (default: {' '.join(CASES)})")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    images = frames(args.scene, args.frames)
    print(f"{args.scene}: {len(images)} frames, torch {torch.__version__} on {args.threads} threads")
    print(f"{'model':<12} {'image@model':<13} {'median s':>9} {'min':>7} {'max':>7} {'segments':>9}")
    for model in args.models:
        for case in args.cases:
            r = bench(model, images, case)
            print(f"{model:<12} {case:<13} {r['median']:9.3f} {r['min']:7.3f} {r['max']:7.3f} {r['segments']:9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
