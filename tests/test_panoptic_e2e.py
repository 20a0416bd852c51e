"""End to end on a tiny synthetic scene: map at ground-truth poses, lift, render panoptic labels.

The map's renders must beat the noisy per-frame pseudo-labels in per-frame PQ and, by far, in
scene-level PQ (ids must agree across frames, which per-frame pseudo-label ids do not).
"""

import numpy as np
import pytest

from pathlib import Path

from panotaichi.config import Config, SynthConfig, apply_overrides, load_config
from panotaichi.eval.panoptic import PanopticAccumulator, ScenePanopticAccumulator
from panotaichi.io import open_scene
from panotaichi.panoptic import PanopticLifter
from panotaichi.slam.core import SlamCore
from panotaichi.synth.generate import synth_scene
from panotaichi.types import PanopticLabels


ROOT = Path(__file__).resolve().parents[1]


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
            stats = lifter.lift(res.window, res.replay)
            assert stats.iterations > 0 and np.isfinite(stats.loss)
        accs = {
            k: (PanopticAccumulator(scene.categories), ScenePanopticAccumulator(scene.categories))
            for k in ("map", "pseudo")
        }
        for f in frames:
            ids, segments = lifter.render_panoptic(core.poses[f.index])
            assert ids.shape == (48, 64) and ids.dtype == np.int32
            assert set(np.unique(ids)) - {0} == set(segments)
            for key, pred in (("map", PanopticLabels(ids, segments, scene.categories)), ("pseudo", f.pseudo_labels)):
                for acc in accs[key]:
                    acc.update(f.gt_labels, pred)
        state = lifter.state_dict()
    return {k: (a.result()["pq"], b.result()["pq"]) for k, (a, b) in accs.items()}, lifter, state


@pytest.mark.parametrize("sample_tiles", [1.0, 0.5])
def test_map_beats_pseudo_labels(tiny_scene, sample_tiles):
    cfg = apply_overrides(
        Config(),
        {
            "tracking": {"use_gt_poses": True},
            "mapping": {"iterations": 15},
            "panoptic": {"warmup_iterations": 60, "iterations": 20, "num_regions": 32, "sample_tiles": sample_tiles},
        },
    )
    scores, lifter, state = _run(tiny_scene, cfg)
    (map_pq, map_scene_pq), (pseudo_pq, pseudo_scene_pq) = scores["map"], scores["pseudo"]
    assert map_pq > pseudo_pq
    assert map_scene_pq > pseudo_scene_pq + 10
    # the checkpoint round-trips
    lifter.load_state_dict(state)
    assert all(np.array_equal(a, b) for a, b in zip(lifter.head.state_dict().values(), state["head"].values()))


def test_paper_mode_lifts_all_pixels_of_all_views_with_soft_targets(tiny_scene):
    """configs/paper.toml: Eq. 13 over every labelled pixel of the T views per step, Eq. 12's
    vote-share targets, the window's STL alone; the map still beats its pseudo-labels."""
    cfg = load_config(path=ROOT / "configs" / "paper.toml", preset="synthetic", budget="paper")
    cfg = apply_overrides(
        cfg,
        {
            "tracking": {"use_gt_poses": True},
            "mapping": {"iterations": 15},
            "panoptic": {"warmup_iterations": 60, "iterations": 20, "num_regions": 32},
        },
    )
    assert cfg.panoptic.sample_pixels == 0 and cfg.panoptic.views_per_step == 0 and cfg.stl.soft
    assert cfg.panoptic.replay_views == 0 and cfg.panoptic.final_passes == 0
    with open_scene(tiny_scene) as scene:
        frames = list(scene)[:2]
        core = SlamCore(cfg, scene.intrinsics)
        lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
        window = core.map(frames[0], frames[0].pose_gt).window
        window = core.map(frames[1], frames[1].pose_gt).window
        res = lifter.stl([(f, p) for f, p in sorted(window, key=lambda v: v[0].index)])
        tgt = lifter._target(window[0][0].index, res.labels[0], window[0][1], res.confidence[0])
        labelled = int((res.labels[0].ids > 0).sum())
        assert len(tgt.pixels) <= labelled and len(lifter._sample(tgt)[0]) == len(tgt.pixels)
        assert tgt.weight is not None and 0 < float(tgt.weight.min()) <= float(tgt.weight.max()) <= 1
    scores, _, _ = _run(tiny_scene, cfg)
    (map_pq, map_scene_pq), (pseudo_pq, pseudo_scene_pq) = scores["map"], scores["pseudo"]
    assert map_pq > pseudo_pq
    assert map_scene_pq > pseudo_scene_pq + 10


def test_tile_sampling_draws_only_from_the_rendered_tiles(tiny_scene):
    cfg = apply_overrides(Config(), {"panoptic": {"sample_tiles": 0.25, "sample_pixels": 200}})
    with open_scene(tiny_scene) as scene:
        frame = next(iter(scene))
        core = SlamCore(cfg, scene.intrinsics)
        lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
    tgt = lifter._target(frame.index, frame.pseudo_labels, np.eye(4))
    assert len(tgt.occupied) == 12  # 64x48 in 16-pixel tiles, every one labelled
    for _ in range(5):
        pick, tiles = lifter._sample(tgt)
        assert tiles.shape == (3, 4) and int(tiles.sum()) == 3  # ceil(0.25 * 12)
        assert len(pick) == 200 and len(set(pick.tolist())) == 200
        px = tgt.pixels[pick]
        assert bool(tiles[px // 64 // 16, px % 64 // 16].all())


def test_replay_lifts_a_keyframe_from_outside_the_window(tiny_scene):
    cfg = apply_overrides(
        Config(),
        {
            "tracking": {"use_gt_poses": True},
            "mapping": {"iterations": 2, "window": 2, "keyframe_every": 1},
            "panoptic": {"warmup_iterations": 2, "iterations": 3, "num_regions": 16, "replay_views": 1},
        },
    )
    with open_scene(tiny_scene) as scene:
        core = SlamCore(cfg, scene.intrinsics)
        lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
        for f in scene:
            res = core.map(f, f.pose_gt)
            inside = {fr.index for fr, _ in res.window}
            # window: the frame and the last keyframe; the keyframes before it are outside
            assert len(res.replay) == (1 if f.index >= 2 else 0)
            assert all(fr.index not in inside and fr.index < f.index - 1 for fr, _ in res.replay)
            stats = lifter.lift(res.window, res.replay)
            assert stats.frames == len(res.window) + len(res.replay)  # the replayed view is trained on


def _anchoring_config(num_regions: int, anchor_after: int) -> Config:
    """Short lifting on the tiny scene's true poses, with this many regions and binding delay."""
    return apply_overrides(
        Config(),
        {
            "tracking": {"use_gt_poses": True},
            "mapping": {"iterations": 2},
            "panoptic": {
                "warmup_iterations": 3,
                "iterations": 3,
                "num_regions": num_regions,
                "anchor_after": anchor_after,
            },
        },
    )


def test_a_track_seen_in_enough_frames_keeps_its_region(tiny_scene):
    cfg = _anchoring_config(num_regions=16, anchor_after=2)
    with open_scene(tiny_scene) as scene:
        core = SlamCore(cfg, scene.intrinsics)
        lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
        bound: dict[int, int] = {}
        for f in scene:
            res = core.map(f, core.track(f).pose)
            lifter.lift(res.window, res.replay)
            assert all(lifter.anchors[t] == r for t, r in bound.items())  # once bound, for good
            assert len(set(lifter.anchors.values())) == len(lifter.anchors)  # a region per track
            assert all(len(frames) < 2 for frames in lifter.sightings.values())
            bound = dict(lifter.anchors)
        assert len(bound) >= 3  # the scene's stuff and things are seen from every frame
        state = lifter.state_dict()
    again = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
    again.load_state_dict(state)
    assert again.anchors == bound and again.sightings == lifter.sightings
    paper = apply_overrides(cfg, {"stl": {"persistent": False}})
    assert not PanopticLifter(paper, scene.intrinsics, scene.categories, core.gmap).anchoring


def _mapped_and_lifted(scene, cfg: Config) -> tuple[SlamCore, PanopticLifter]:
    """The open scene's frames tracked, mapped and lifted one after another."""
    core = SlamCore(cfg, scene.intrinsics)
    lifter = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
    for f in scene:
        res = core.map(f, core.track(f).pose)
        lifter.lift(res.window, res.replay)
    return core, lifter


def test_binding_leaves_regions_free_for_new_tracks(tiny_scene):
    with open_scene(tiny_scene) as scene:
        _, lifter = _mapped_and_lifted(scene, _anchoring_config(num_regions=4, anchor_after=1))
    segments = len(set(lifter.stl.stuff_ids.values())) + sum(lifter.stl.track_thing)
    assert segments > 4  # more tracks than regions came ...
    assert len(lifter.anchors) == 3  # ... and of the 4 regions one is kept free for them


def test_the_final_pass_trains_on_every_keyframe_and_lowers_their_loss(tiny_scene):
    every_frame = {"mapping": {"keyframe_every": 1}, "panoptic": {"sample_pixels": 0}}
    cfg = apply_overrides(_anchoring_config(num_regions=16, anchor_after=3), every_frame)
    with open_scene(tiny_scene) as scene:
        core, lifter = _mapped_and_lifted(scene, cfg)
        keyframes = [(v.frame, v.c2w) for v in core.keyframes.views]
        targets = [lifter._recalled(f, p) for f, p in keyframes]

        def loss() -> float:
            return float(np.mean([lifter._view_loss(t).total.item() for t in targets]))

        off = PanopticLifter(
            apply_overrides(cfg, {"panoptic": {"final_passes": 0}}), scene.intrinsics, scene.categories, core.gmap
        )
        assert off.refine(keyframes) == 0
        fresh = PanopticLifter(cfg, scene.intrinsics, scene.categories, core.gmap)
        assert fresh.refine(keyframes) == 0  # nothing lifted yet: STL's memory labels no pixel
        before = loss()
        assert lifter.refine(keyframes) == cfg.panoptic.final_passes * len(keyframes) == 3 * 8
        assert loss() < 0.95 * before  # 0.86 here
