"""A finished run's map, rendered again with other inference settings, and scored.

Loads RUN/checkpoint.pt (the final map and head), applies overrides to RUN/config.toml
(`panoptic.min_area`, `panoptic.stuff_radius`, ... : what `render_panoptic` reads; the training
is not redone), renders the panoptic labels at the run's own poses on every N-th frame into
OUT/panoptic/ and scores them against the scene's ground truth as `panotaichi eval` does.

(`tools/rerender_panoptic.py` is its command line; `tools/bench_panoptic.py` scores its inference
variants this way, on the default run's map.)
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from tqdm import tqdm

from panotaichi.config import apply_overrides, load_config, parse_set
from panotaichi.errors import UserError
from panotaichi.eval.report import evaluate_run
from panotaichi.io import open_scene
from panotaichi.io.labels import PanopticWriter
from panotaichi.pipeline.checkpoint import load_checkpoint
from panotaichi.pipeline.run import default_core, default_lifter


def rerender(run: Path, scene_dir, out: Path, every: int = 5, sets=(), per_class: bool = False) -> dict:
    """Render RUN's final map at its poses on every `every`-th frame into out/panoptic/ with
    RUN/config.toml plus `sets` (["section.field=value"]); returns the scores of out/."""
    if Path(out).resolve() == Path(run).resolve():
        raise UserError(f"{out}: the output folder must not be the run's own (its panoptic/ would be replaced)")
    cfg = apply_overrides(load_config(run / "config.toml"), parse_set(list(sets)), "--set")
    with open_scene(scene_dir, cfg.reader) as scene:
        intrinsics, categories = scene.intrinsics, scene.categories
    ck = load_checkpoint(run)
    core = default_core(cfg, intrinsics)
    core.load_state_dict(ck["core"])
    lifter, why = default_lifter(cfg, intrinsics, categories, core.gmap)
    if lifter is None or ck["lifter"] is None:
        raise UserError(f"{run}: no panoptic state to render ({why or 'a geometry-only run'})")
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
