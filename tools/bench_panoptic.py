"""Panoptic reconstruction benchmark: map renders vs pseudo-labels, and the STL ablation.

For each scene (synthesised here at each --noise level, or given with --scene) it scores the
pseudo-labels with `evaluate_labels` and runs the pipeline once per variant, scoring the run
folder with `evaluate_run` (what `panotaichi eval` prints):

    geometry  --no-panoptic (ATE / PSNR without the panoptic losses)
    nostl     the head learns from the raw per-frame pseudo-labels
    stl2      STL over T = 2 frames
    stl4      STL over T = 4 frames (the paper's setting)
    persist   STL over T = 4 frames with the persistent voxel memory (the default)

Results go to OUT/results.json and a markdown table on stdout. Runs are slow on a CPU: keep
scenes small (the defaults take minutes per variant on 2 cores).

    .venv/bin/python tools/bench_panoptic.py --out /tmp/bench --noise 1,2 --frames 40 --size 128x96
    .venv/bin/python tools/bench_panoptic.py --out /tmp/bench7 --scene ../shared/data/7scenes-redkitchen \\
        --variants stl4 --set reader.size=160x120 --set reader.stride=4 --gt-poses
"""

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

# tools/profile.py would shadow the standard library's `profile`, which torch.optim imports
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from panotaichi import backend  # noqa: E402
from panotaichi.config import SynthConfig, load_config, parse_set  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.eval.report import evaluate_labels, evaluate_run  # noqa: E402
from panotaichi.io import detect_layout  # noqa: E402
from panotaichi.pipeline import run as run_pipeline  # noqa: E402

VARIANTS = {
    "geometry": {"panoptic": {"enabled": False}},
    "nostl": {"stl": {"enabled": False}},
    "stl2": {"stl": {"frames": 2, "persistent": False}},
    "stl4": {"stl": {"frames": 4, "persistent": False}},
    "persist": {"stl": {"frames": 4, "persistent": True}},
}
KEYS = ("pq", "sq", "rq", "miou", "pq_scene", "id_consistency", "ate_rmse_cm", "psnr")


def _merge(a: dict, b: dict) -> dict:
    out = {k: dict(v) for k, v in a.items()}
    for sec, vals in b.items():
        out.setdefault(sec, {}).update(vals)
    return out


def _row(name: str, scores: dict, seconds: float | None = None) -> str:
    cells = [f"{scores[k]:.1f}" if isinstance(scores.get(k), (int, float)) else "-" for k in KEYS]
    return f"| {name} | " + " | ".join(cells) + f" | {'-' if seconds is None else f'{seconds:.0f}'} |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for scenes, runs and results.json")
    ap.add_argument("--scene", help="an existing scene instead of synthetic ones")
    ap.add_argument("--noise", default="1,2", help="comma list of synthetic label-noise levels")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {list(VARIANTS)}")
    ap.add_argument("--gt-poses", action="store_true", help="map at the ground-truth poses (no tracking)")
    ap.add_argument("--arch", default="cpu", choices=backend.ARCHES)
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise UserError(f"unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    backend.init(arch=args.arch)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = parse_set(args.set)
    if args.gt_poses:
        base = _merge(base, {"tracking": {"use_gt_poses": True}})

    scenes = []
    if args.scene:
        scenes.append(Path(args.scene))
    else:
        from panotaichi.synth.generate import synth_scene

        for level in args.noise.split(","):
            where = out / f"synth_s{args.seed}_{args.size}_f{args.frames}_n{level}"
            if not where.exists():
                synth_scene(where, SynthConfig(seed=args.seed, frames=args.frames, size=args.size, noise=float(level)))
            scenes.append(where)

    results_path = out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for scene in scenes:
        layout = detect_layout(scene)
        preset = "synthetic" if not args.scene else layout
        res = results.setdefault(scene.name, {})
        cfg0 = load_config(preset=preset, overrides=base)
        if "pseudo" not in res:
            res["pseudo"] = evaluate_labels(scene, "pred", cfg0.reader, cfg0.eval)
        for v in variants:
            if v in res:
                continue  # done by an earlier, interrupted invocation
            cfg = load_config(preset=preset, overrides=_merge(base, VARIANTS[v]))
            run_dir = out / f"{scene.name}_{v}"
            if run_dir.exists():  # left by an interrupted invocation: this variant has no result yet
                shutil.rmtree(run_dir)
            t0 = time.perf_counter()
            metrics = run_pipeline(scene, cfg, run_dir, evaluate=False)
            seconds = time.perf_counter() - t0
            scores = evaluate_run(run_dir, scene, cfg.reader, cfg.eval)
            res[v] = {**scores, "seconds": seconds, "seconds_per_frame": metrics.get("seconds_per_frame")}
            results_path.write_text(json.dumps(results, indent=1, default=float))
        results_path.write_text(json.dumps(results, indent=1, default=float))

    for scene, res in results.items():
        print(f"\n### {scene}\n")
        print("| labels | " + " | ".join(KEYS) + " | s |")
        print("|---" * (len(KEYS) + 2) + "|")
        for name, scores in res.items():
            print(_row(name, scores, scores.get("seconds")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
