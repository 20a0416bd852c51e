"""End to end on a tiny synthetic scene: map at ground-truth poses, lift, render panoptic labels.

The map's renders must beat the noisy per-frame pseudo-labels in per-frame PQ and, by far, in
scene-level PQ (ids must agree across frames, which per-frame pseudo-label ids do not).
"""

import numpy as np
import pytest

from panotaichi.config import Config, SynthConfig, apply_overrides
from panotaichi.eval.metrics import PanopticAccumulator, ScenePanopticAccumulator
from panotaichi.io import open_scene
from panotaichi.panoptic import PanopticLifter
from panotaichi.slam.core import SlamCore
from panotaichi.synth.generate import synth_scene
from panotaichi.types import PanopticLabels


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return synth_scene(tmp_path_factory.mktemp("scene"), SynthConfig(seed=0, frames=8, size="64x48"), progress=False)


def _run(scene_dir, cfg):
    with open_scene(scene_dir) as scene:
        frames = list(scene)
        core = SlamCore(cfg, scene.intrinsics)
        lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
        for f in frames:
            res = core.map(f, core.track(f).pose)
            stats = lifter.lift(res.window)
            assert stats.iterations > 0 and np.isfinite(stats.loss)
        accs = {k: (PanopticAccumulator(scene.categories), ScenePanopticAccumulator(scene.categories))
                for k in ("map", "pseudo")}
        for f in frames:
            ids, segments = lifter.render_panoptic(core.poses[f.index])
            assert ids.shape == (48, 64) and ids.dtype == np.int32
            assert set(np.unique(ids)) - {0} == set(segments)
            for key, pred in (("map", PanopticLabels(ids, segments, scene.categories)), ("pseudo", f.pseudo_labels)):
                for acc in accs[key]:
                    acc.update(f.gt_labels, pred)
        state = lifter.state_dict()
    return {k: (a.result()["pq"], b.result()["pq"]) for k, (a, b) in accs.items()}, lifter, state


def test_map_beats_pseudo_labels(tiny_scene):
    cfg = apply_overrides(Config(), {
        "tracking": {"use_gt_poses": True}, "mapping": {"iterations": 15},
        "panoptic": {"warmup_iterations": 60, "iterations": 20, "num_regions": 32},
    })
    scores, lifter, state = _run(tiny_scene, cfg)
    (map_pq, map_scene_pq), (pseudo_pq, pseudo_scene_pq) = scores["map"], scores["pseudo"]
    assert map_pq > pseudo_pq
    assert map_scene_pq > pseudo_scene_pq + 10
    # the checkpoint round-trips
    lifter.load_state_dict(state)
    assert all(np.array_equal(a, b) for a, b in zip(lifter.head.state_dict().values(), state["head"].values()))
