"""A finished run's map, rendered again with other inference settings, and scored.

Loads RUN/checkpoint.pt (the final map and head), applies `--set` overrides to RUN/config.toml
(`panoptic.min_area`, `panoptic.stuff_radius`, ... : what `render_panoptic` reads; the training
is not redone), renders the panoptic labels at the run's own poses on every N-th frame into
OUT/panoptic/ and scores them against the scene's ground truth as `panotaichi eval` does.

    .venv/bin/python tools/rerender_panoptic.py RUN SCENE --out /tmp/rr --set panoptic.stuff_radius=0
    .venv/bin/python tools/rerender_panoptic.py RUN SCENE --out /tmp/rr --per-class
"""

import argparse
import shutil
import sys
from pathlib import Path

from tqdm import tqdm

# tools/profile.py would shadow the standard library's `profile`, which torch.optim imports
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from panotaichi import backend  # noqa: E402
from panotaichi.config import apply_overrides, load_config, parse_set  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.eval.report import evaluate_run, format_table  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402
from panotaichi.io.labels import PanopticWriter  # noqa: E402
from panotaichi.pipeline.checkpoint import load_checkpoint  # noqa: E402
from panotaichi.pipeline.run import default_core, default_lifter  # noqa: E402


def rerender(run: Path, scene_dir, out: Path, every: int = 5, sets=(), per_class: bool = False) -> dict:
    """Render RUN's final map at its poses on every `every`-th frame into out/panoptic/ with
    RUN/config.toml plus `sets` (["section.field=value"]); returns the scores of out/."""
    cfg = apply_overrides(load_config(run / "config.toml"), parse_set(list(sets)), "--set")
    with open_scene(scene_dir, cfg.reader) as scene:
        intrinsics, categories = scene.intrinsics, scene.categories
    ck = load_checkpoint(run)
    core = default_core(cfg, intrinsics)
    core.load_state_dict(ck["core"])
    lifter, why = default_lifter(cfg, intrinsics, categories, core.gmap)
    if lifter is None or ck["lifter"] is None:
        raise SystemExit(f"error: {run}: no panoptic state to render ({why or 'a geometry-only run'})")
    lifter.load_state_dict(ck["lifter"])
    shutil.rmtree(out / "panoptic", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(run / "trajectory.txt", out / "trajectory.txt")
    writer = PanopticWriter(out / "panoptic", categories, flush_every=25)
    picks = [r for r in ck["rows"] if r[0] % every == 0]
    for index, name, _, pose in tqdm(picks, desc="render", unit="frame", file=sys.stderr, leave=False):
        ids, segments = lifter.render_panoptic(pose)
        writer.write(name, ids, segments, image_id=index)
    writer.close()
    evl = apply_overrides(cfg, {"eval": {"eval_every": every}}, "--eval-every").eval
    return evaluate_run(out, scene_dir, cfg.reader, evl, per_class=per_class, progress=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder with checkpoint.pt and config.toml")
    ap.add_argument("scene", help="the scene the run was made on")
    ap.add_argument("--out", type=Path, required=True, help="folder for panoptic/ (replaced)")
    ap.add_argument("--eval-every", type=int, default=5, help="render and score every N-th frame")
    ap.add_argument("--per-class", action="store_true", help="also list every class's scores")
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    backend.init(arch="cpu")
    try:
        scores = rerender(args.run, args.scene, args.out, args.eval_every, args.set, args.per_class)
    except UserError as e:  # no checkpoint, a bad --set, a scene that does not open: one line
        raise SystemExit(f"error: {e}") from None
    print(format_table(scores))
    return 0


if __name__ == "__main__":
    sys.exit(main())
