"""STL alone: how good are its refined labels? No map, no head, minutes instead of hours.

Streams a scene with ground-truth poses and labels, builds each frame's lifting window as the
pipeline does (the frame and the keyframes overlapping it most, every `mapping.keyframe_every`
frames a keyframe), runs Spatial-Temporal Lifting on it and scores the frame's refined labels
against the ground truth beside its raw pseudo-labels: PQ (things / stuff), SQ, RQ, scene-level
PQ, and per class TP / FP / FN. Refined segments under --min-pixels go to void before scoring
(the lifter ignores targets under `panoptic.min_target_pixels` alike).

    .venv/bin/python tools/stl_quality.py SCENE --frames 300
    .venv/bin/python tools/stl_quality.py SCENE --set stl.persistent=true --set stl.stuff_by_class=false
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

# tools/profile.py would shadow the standard library's `profile`, which torch.optim imports
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from panotaichi import backend  # noqa: E402
from panotaichi.config import load_config, parse_set  # noqa: E402
from panotaichi.eval.panoptic import PanopticAccumulator, ScenePanopticAccumulator  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402
from panotaichi.slam.keyframes import Keyframes, view_of  # noqa: E402
from panotaichi.stl import SpatialTemporalLifting  # noqa: E402
from panotaichi.types import PanopticLabels  # noqa: E402


def drop_small(labels: PanopticLabels, min_pixels: int) -> PanopticLabels:
    ids, counts = np.unique(labels.ids, return_counts=True)
    small = ids[counts < min_pixels]
    return PanopticLabels(
        np.where(np.isin(labels.ids, small), 0, labels.ids).astype(np.int32), labels.segments, labels.categories
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--frames", type=int, default=300, help="frames streamed")
    ap.add_argument("--eval-every", type=int, default=5, help="score every N-th frame")
    ap.add_argument("--min-pixels", type=int, default=16, help="refined segments smaller than this are void")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    backend.init(arch="cpu")
    over = parse_set(args.set)
    over.setdefault("reader", {}).setdefault("size", args.size)
    cfg = load_config(preset="synthetic", overrides=over)
    t0 = time.perf_counter()
    with open_scene(args.scene, cfg.reader) as scene:
        stl = SpatialTemporalLifting(cfg.stl, scene.categories)
        keyframes = Keyframes(scene.intrinsics)
        accs = {
            k: (PanopticAccumulator(scene.categories), ScenePanopticAccumulator(scene.categories))
            for k in ("pseudo", "stl")
        }
        for frame in scene:
            if frame.index >= args.frames:
                break
            current = view_of(frame, frame.pose_gt, "cpu")
            window = keyframes.window(current, cfg.mapping.window)
            views = sorted([(v.frame, v.c2w) for v in window][: cfg.stl.frames], key=lambda v: v[0].index)
            refined = stl(views).labels[[f.index for f, _ in views].index(frame.index)]
            if frame.index % cfg.mapping.keyframe_every == 0:
                keyframes.add(current)
            if frame.index % args.eval_every == 0 and frame.gt_labels is not None:
                for key, lab in (("pseudo", frame.pseudo_labels), ("stl", drop_small(refined, args.min_pixels))):
                    for acc in accs[key]:
                        acc.update(frame.gt_labels, lab)
    print(f"{args.scene}: {args.frames} frames, stl {cfg.stl}, {time.perf_counter() - t0:.0f} s")
    for key, (acc, scene_acc) in accs.items():
        r, s = acc.result(), scene_acc.result()
        print(
            f"{key:7s} PQ {r['pq']:.1f} (things {r['pq_th']:.1f}, stuff {r['pq_st']:.1f}) SQ {r['sq']:.1f} "
            f"RQ {r['rq']:.1f} | scene PQ {s['pq']:.1f} (things {s['pq_th']:.1f})"
        )
        cats = scene.categories
        print("   TP/FP/FN", {cats[c].name: (v["tp"], v["fp"], v["fn"]) for c, v in r["per_class"].items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
