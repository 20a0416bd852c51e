"""Panoptic ablation: the map's labels against its pseudo-labels, per variant, over seeds and noise.

For each synthetic scene (every --seeds x --noise pair, made here and cached in OUT, or one
--scene) it scores the pseudo-labels (`evaluate_labels`) and runs `stream` once per variant
with the settings `stream` picks itself (the cpu budget on the CPU, threaded), scoring the run
folder with `evaluate_run` (what `panotaichi eval` prints). Variants, each one change against
the defaults:

    default      stream's defaults
    paper        --budget paper --config configs/paper.toml (PanoSLAM as written)
    window       STL over each window's T frames only (the paper's), no memory over the sequence
    stuff_class  a stuff segment joins its class's one track, not the track of its voxels
    no_anchor    every view's regions matched afresh (no STL track bound to a region)
    no_split     a thing track that one view merged stays merged
    keep         a segment keeps its pixels unless most of them are outvoted in their voxels
    no_replay    lifting trains on the window only (no keyframes from STL's memory of elsewhere)
    no_final_pass  no last lifting pass over every keyframe at the end of the run
    hard         targets 0/1 (the voxel majority), not weighted by its vote share (Eq. 12's mean)
    cull         a track found in under a quarter of the frames that see it is void in the targets
    uniform      every pixel a lifting step scores drawn uniformly, none by segment
    nostl        the raw per-frame pseudo-labels, no STL
    geometry     --no-panoptic (tracking and lifting time without the semantic layer)

and three inference variants, scored on the default run's own map rendered again with one
inference setting changed (`pipeline/rerender.py`: no second training, so no training noise):

    conf08       regions kept above confidence 0.8 (MaskFormer's) instead of 0.5
    any_area     regions kept however few pixels they hold
    no_average   stuff masks taken per pixel, not averaged over 9x9 pixels

Results go to OUT/results.json (an interrupted invocation picks up where it stopped) and one
markdown table per noise level, means over the seeds, on stdout; `--report` prints the tables of
what OUT holds without running the rest (the last column says how many runs a row has). On two
cores a 300-frame run takes about 20 minutes: --frames and --size make smaller ablations.

    .venv/bin/python tools/bench_panoptic.py --out /tmp/abl --seeds 0,1,2 --noise 0.7,1.0 --frames 100
    .venv/bin/python tools/bench_panoptic.py --out /tmp/abl7 --scene ../shared/data/7scenes-redkitchen \\
        --variants default --set reader.stride=4
"""

import argparse
import json
import shutil
import statistics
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
from panotaichi.pipeline.rerender import rerender  # noqa: E402

PAPER_TOML = Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
VARIANTS: dict[str, dict] = {
    "default": {},
    "paper": {},  # --budget paper + configs/paper.toml, see _config
    "window": {"stl": {"persistent": False}},
    "stuff_class": {"stl": {"stuff_by_class": True}},
    "no_anchor": {"panoptic": {"anchor_tracks": False}},
    "no_split": {"stl": {"split_merged": False}},
    "keep": {"stl": {"keep_segments": True}},
    "no_replay": {"panoptic": {"replay_views": 0}},
    "no_final_pass": {"panoptic": {"final_passes": 0}},
    "hard": {"stl": {"soft": False}},
    "cull": {"stl": {"min_found": 0.25}},
    "uniform": {"panoptic": {"balance": 0.0}},
    "nostl": {"stl": {"enabled": False}},
    "geometry": {"panoptic": {"enabled": False}},
}
INFERENCE: dict[str, list[str]] = {
    "conf08": ["panoptic.confidence_threshold=0.8"],
    "any_area": ["panoptic.min_area=0.0"],
    "no_average": ["panoptic.stuff_radius=0"],
}
COLUMNS = (
    ("PQ", "pq"),
    ("PQ th", "pq_th"),
    ("PQ st", "pq_st"),
    ("SQ", "sq"),
    ("RQ", "rq"),
    ("mIoU", "miou"),
    ("scene PQ", "pq_scene"),
    ("id cons.", "id_consistency"),
    ("ATE cm", "ate_rmse_cm"),
    ("lift s/fr", "lifting_s"),
    ("s/fr", "frame_s"),
)


def _merge(a: dict, b: dict) -> dict:
    out = {k: dict(v) for k, v in a.items()}
    for sec, vals in b.items():
        out.setdefault(sec, {}).update(vals)
    return out


def _config(variant: str, preset: str, base: dict, budget: str):
    if variant == "paper":
        return load_config(path=PAPER_TOML, preset=preset, overrides=base, budget="paper")
    return load_config(preset=preset, overrides=_merge(base, VARIANTS[variant]), budget=budget)


def _scenes(args, out: Path) -> list[tuple[str, Path]]:
    """[(noise label, scene folder)]."""
    if args.scene:
        return [("-", Path(args.scene))]
    from panotaichi.synth.generate import synth_scene

    scenes = []
    for level in args.noise.split(","):
        for seed in args.seeds.split(","):
            where = out / f"synth_s{seed}_{args.size}_f{args.frames}_n{level}"
            if not where.exists():
                synth_scene(where, SynthConfig(seed=int(seed), frames=args.frames, size=args.size, noise=float(level)))
            scenes.append((level, where))
    return scenes


def _run_variant(scene: Path, variant: str, preset: str, base: dict, budget: str, run_dir: Path) -> dict:
    cfg = _config(variant, preset, base, budget)
    if run_dir.exists():  # left by an interrupted invocation: this variant has no result yet
        shutil.rmtree(run_dir)
    t0 = time.perf_counter()
    metrics = run_pipeline(scene, cfg, run_dir, evaluate=False)
    seconds = time.perf_counter() - t0
    scores = evaluate_run(run_dir, scene, cfg.reader, cfg.eval, progress=False)
    per_frame = metrics.get("seconds_per_frame") or {}
    frames = max(int(metrics.get("frames") or 1), 1)
    return {**scores, "seconds": seconds, "frame_s": seconds / frames, "lifting_s": per_frame.get("lifting")}


def _rerender_variant(scene: Path, variant: str, out: Path, every: int) -> dict:
    default_run = out / f"{scene.name}_default"
    return rerender(default_run, scene, out / f"{scene.name}_{variant}", every, INFERENCE[variant])


def _table(rows: dict[str, list[dict]]) -> str:
    head = "| variant | " + " | ".join(c for c, _ in COLUMNS) + " | runs |"
    lines = [head, "|---" * (len(COLUMNS) + 2) + "|"]
    for name, runs in rows.items():
        cells = []
        for _, key in COLUMNS:
            vals = [r[key] for r in runs if isinstance(r.get(key), (int, float))]
            cells.append(f"{statistics.mean(vals):.{2 if key.endswith('_s') else 1}f}" if vals else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {len(runs)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for scenes, runs and results.json")
    ap.add_argument("--scene", help="an existing scene instead of synthetic ones")
    ap.add_argument("--seeds", default="0,1,2", help="comma list of synthetic scene seeds")
    ap.add_argument("--noise", default="0.7,1.0", help="comma list of synthetic label-noise levels")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--variants", default="default,paper", help=f"comma list of {list(VARIANTS) + list(INFERENCE)}")
    ap.add_argument("--sequential", action="store_true", help="run the stages in one thread")
    ap.add_argument("--gt-poses", action="store_true", help="map at the ground-truth poses (no tracking)")
    ap.add_argument("--budget", default="auto", choices=("auto", "cpu", "paper"), help="as stream's")
    ap.add_argument("--eval-every", type=int, default=5, help="score every N-th frame")
    ap.add_argument("--arch", default="cpu", choices=backend.ARCHES)
    ap.add_argument(
        "--report", action="store_true", help="print the tables of OUT/results.json, running nothing that is missing"
    )
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    variants = args.variants.split(",")
    bad = [v for v in variants if v not in VARIANTS and v not in INFERENCE]
    if bad:
        ap.error(f"unknown variant(s) {bad}; choose from {list(VARIANTS) + list(INFERENCE)}")
    if any(v in INFERENCE for v in variants) and "default" not in variants:
        variants.insert(0, "default")  # the map the inference variants render again
    variants = [v for v in variants if v not in INFERENCE] + [v for v in variants if v in INFERENCE]
    info = backend.init(arch=args.arch)
    budget = args.budget if args.budget != "auto" else ("cpu" if info.arch == "cpu" else "paper")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = _merge(parse_set(args.set), {"eval": {"eval_every": args.eval_every}})
    if args.gt_poses:
        base = _merge(base, {"tracking": {"use_gt_poses": True}})
    if args.sequential:
        base = _merge(base, {"pipeline": {"sequential": True}})

    results_path = out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    tables: dict[str, dict[str, list[dict]]] = {}
    for level, scene in _scenes(args, out):
        preset = "synthetic" if not args.scene else detect_layout(scene)
        res = results.setdefault(scene.name, {})
        if "pseudo" not in res:
            cfg0 = _config("default", preset, base, budget)
            res["pseudo"] = evaluate_labels(scene, "pred", cfg0.reader, cfg0.eval, progress=False)
        for v in variants:
            if v not in res and not args.report:  # else done by an earlier, interrupted invocation
                print(f"{scene.name}: {v} ...", file=sys.stderr, flush=True)
                if v in INFERENCE:
                    res[v] = _rerender_variant(scene, v, out, args.eval_every)
                else:
                    res[v] = _run_variant(scene, v, preset, base, budget, out / f"{scene.name}_{v}")
                results_path.write_text(json.dumps(results, indent=1, default=float))
        for name in ["pseudo"] + variants:
            runs = tables.setdefault(level, {}).setdefault(name, [])
            if name in res:
                runs.append(res[name])
    results_path.write_text(json.dumps(results, indent=1, default=float))
    for level, rows in tables.items():
        print(f"\n### noise {level}: means over {len(rows['pseudo'])} scene(s), {args.frames} frames {args.size}\n")
        print(_table(rows))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UserError as e:  # a bad --set, a scene that does not open: one line
        sys.exit(f"error: {e}")
