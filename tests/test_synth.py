"""`panotaichi synth`: layout, determinism, ground-truth consistency, pose convention, camera path,
and the 2D label-noise model (each error kind on its own, and the scaling by --noise)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from panotaichi.cli import main
from panotaichi.config import SynthConfig
from panotaichi.eval.panoptic import PanopticAccumulator
from panotaichi.io import open_scene
from panotaichi.synth import CATEGORY_BY_NAME, CATEGORY_DICT, CONFUSABLE
from panotaichi.synth.camera_path import camera_path
from panotaichi.synth.label_noise import pseudo_labels
from panotaichi.synth.room import generate_room
from panotaichi.types import Intrinsics, PanopticLabels, Segment

FRAMES = 12
SIZE = "64x48"


def reprojection_rel_error(
    depth_a: np.ndarray, pose_a: np.ndarray, depth_b: np.ndarray, pose_b: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Back-project every valid pixel of view a, move it by the poses into view b, and return
    |depth b measures there - its z in b| / depth b for the points that land inside b."""
    H, W = depth_a.shape
    rows, cols = np.nonzero(depth_a > 0)
    z = depth_a[rows, cols].astype(np.float64)
    pts = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
    T = np.linalg.inv(pose_b) @ pose_a
    pb = pts @ T[:3, :3].T + T[:3, 3]
    front = pb[:, 2] > 1e-6
    pb = pb[front]
    u = np.rint(K[0, 0] * pb[:, 0] / pb[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * pb[:, 1] / pb[:, 2] + K[1, 2]).astype(int)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    measured = depth_b[v[inside], u[inside]].astype(np.float64)
    ok = measured > 0
    return np.abs(measured[ok] - pb[inside, 2][ok]) / measured[ok]


def _hash_tree(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "room"
    assert main(["synth", str(out), "--seed", "3", "--frames", str(FRAMES), "--size", SIZE]) == 0
    return out


def test_layout_matches_formats(scene):
    res = scene / "results"
    assert sorted(p.name for p in res.glob("frame*.jpg")) == [f"frame{i:06d}.jpg" for i in range(FRAMES)]
    depth = cv2.imread(str(res / "depth000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (48, 64)
    cam = json.loads((scene / "cam_params.json").read_text())["camera"]
    assert cam == {"w": 64, "h": 48, "fx": 32.0, "fy": 32.0, "cx": 31.5, "cy": 23.5, "scale": 6553.5}
    lines = (scene / "traj.txt").read_text().splitlines()
    assert len(lines) == FRAMES and all(len(ln.split()) == 16 for ln in lines)
    gt = json.loads((scene / "panoptic_gt" / "panoptic.json").read_text())
    assert [c["id"] for c in gt["categories"]] == sorted(CATEGORY_DICT)
    assert len(gt["annotations"]) == FRAMES

    sc = open_scene(scene)
    assert sc.layout == "replica" and len(sc) == FRAMES
    assert sc.intrinsics == Intrinsics(32.0, 32.0, 31.5, 23.5, 64, 48)
    assert sc.has_poses and sc.has_pseudo_labels and sc.has_gt_labels
    f = sc.frame(0)
    assert f.color.shape == (48, 64, 3) and f.depth.dtype == np.float32
    # depth units: metres within a room a few metres across, every pixel hits something
    assert 0.2 < f.depth.min() and f.depth.max() < 10
    np.testing.assert_allclose(f.depth, depth / 6553.5, atol=1e-6)
    sc.close()


def test_same_arguments_same_bytes(scene, tmp_path):
    again = tmp_path / "again"
    assert main(["synth", str(again), "--seed", "3", "--frames", str(FRAMES), "--size", SIZE]) == 0
    assert _hash_tree(again) == _hash_tree(scene)
    other = tmp_path / "other"
    assert main(["synth", str(other), "--seed", "4", "--frames", "2", "--size", SIZE]) == 0
    assert _hash_tree(other)["results/frame000000.jpg"] != _hash_tree(scene)["results/frame000000.jpg"]


def test_gt_ids_are_scene_consistent(scene):
    """The same surface point seen in two frames carries the same ground-truth id; stuff has one
    segment per class; every thing id keeps its class."""
    sc = open_scene(scene)
    frames = [sc.frame(i) for i in (0, 8)]
    class_of: dict[int, int] = {}
    for f in (sc.frame(i) for i in range(FRAMES)):
        cats = [s.category_id for s in f.gt_labels.segments.values() if not CATEGORY_DICT[s.category_id].isthing]
        assert len(cats) == len(set(cats))
        for s in f.gt_labels.segments.values():
            assert class_of.setdefault(s.id, s.category_id) == s.category_id
    a, b = frames
    K = sc.intrinsics.K
    rows, cols = np.nonzero(a.depth > 0)
    z = a.depth[rows, cols]
    pts = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], 1)
    T = np.linalg.inv(b.pose_gt) @ a.pose_gt
    pb = pts @ T[:3, :3].T + T[:3, 3]
    u = np.rint(K[0, 0] * pb[:, 0] / pb[:, 2] + K[0, 2]).astype(int)
    v = np.rint(K[1, 1] * pb[:, 1] / pb[:, 2] + K[1, 2]).astype(int)
    inside = (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
    seen = np.abs(b.depth[v[inside], u[inside]] - pb[inside, 2]) < 0.01  # co-visible, not occluded
    ida = a.gt_labels.ids[rows[inside][seen], cols[inside][seen]]
    idb = b.gt_labels.ids[v[inside][seen], u[inside][seen]]
    assert seen.sum() > 500
    assert np.mean(ida == idb) > 0.97  # the rest are pixels on a boundary after rounding
    sc.close()


def test_pose_convention_synthetic(scene):
    sc = open_scene(scene)
    a, b = sc.frame(0), sc.frame(10)
    err = reprojection_rel_error(a.depth, a.pose_gt, b.depth, b.pose_gt, sc.intrinsics.K)
    assert len(err) > 0.3 * a.depth.size
    assert np.median(err) < 0.02
    sc.close()


def test_camera_path_moves_like_replica_and_stays_clear_of_furniture():
    for seed in range(3):
        room = generate_room(np.random.default_rng([seed, 0]))
        poses = camera_path(np.random.default_rng([seed, 1]), 400, room)
        step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        rel = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
        angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert 0.005 < step.mean() < 0.02 and step.max() < 0.025
        assert 0.1 < angle.mean() and angle.max() < 1.0
        things = [i for i in room.instances if CATEGORY_BY_NAME[i.category].isthing]
        assert 5 <= len(things) <= 16
        for inst in things:
            v = np.concatenate(inst.vertices)
            lo, hi = v.min(0) - 0.3, v.max(0) + 0.3
            inside = np.all((poses[:, :3, 3] > lo) & (poses[:, :3, 3] < hi), axis=1)
            assert not inside.any(), f"seed {seed}: camera within 30 cm of {inst.category}"


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "x"), "--size", "64by48"]) == 2
    assert "--size '64by48': expected WxH" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "x"), "--frames", "0"]) == 2
    assert "--frames 0" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["synth", str(tmp_path / "file"), "--frames", "1", "--size", "16x16"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_overwrite_replaces_a_longer_scene(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["synth", str(out), "--frames", "5", "--size", "16x16"]) == 0
    (out / "notes.txt").write_text("mine")
    assert main(["synth", str(out), "--frames", "3", "--size", "16x16"]) == 2
    assert "not empty (pass --overwrite" in capsys.readouterr().err
    assert main(["synth", str(out), "--frames", "3", "--size", "16x16", "--overwrite"]) == 0
    assert len(open_scene(out)) == 3 and len(list((out / "panoptic_pred").glob("*.png"))) == 3
    assert (out / "notes.txt").read_text() == "mine"  # only the scene's own files are replaced


# --------------------------------------------------------------------------- label noise


def _toy_frame() -> tuple[np.ndarray, dict[int, Segment]]:
    """120x160: wall above floor; a table touching a chair; a small box; ids as the synth GT."""
    ids = np.full((120, 160), 1000, np.int32)
    ids[70:] = 2000
    ids[50:100, 20:80] = 5001  # table
    ids[60:100, 80:110] = 6001  # chair, touching the table
    ids[20:28, 130:138] = 9001  # small box (64 px < 1% of the image)
    segs = {i: Segment(i, i // 1000) for i in (1000, 2000, 5001, 6001, 9001)}
    return ids, segs


def _only(**rates) -> SynthConfig:
    zero = {
        k: 0.0
        for k in (
            "miss_small",
            "miss_any",
            "merge",
            "split",
            "confuse_thing",
            "confuse_stuff",
            "morph",
            "morph_px",
            "warp_px",
            "boundary_void",
            "spurious",
            "min_area",
        )
    }
    return replace(SynthConfig(), **{**zero, **rates})


def _noisy(cfg: SynthConfig, seed: int = 0, level: float = 1.0):
    ids, segs = _toy_frame()
    return pseudo_labels(ids, segs, CATEGORY_DICT, np.random.default_rng(seed), level, cfg)


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when a and b are the same segmentation up to renaming ids."""
    pairs = np.unique(np.stack([a.ravel(), b.ravel()], 1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def test_noise_zero_is_ground_truth_up_to_ids():
    ids, segs = _toy_frame()
    for seed in range(3):
        out, osegs = pseudo_labels(ids, segs, CATEGORY_DICT, np.random.default_rng(seed), 0.0)
        assert _same_partition(ids, out)
        assert not set(np.unique(out)) & set(segs)  # fresh per-frame ids
        for g in segs:
            p = int(out[ids == g][0])
            assert osegs[p].category_id == segs[g].category_id
    a, _ = pseudo_labels(ids, segs, CATEGORY_DICT, np.random.default_rng(1), 0.0)
    b, _ = pseudo_labels(ids, segs, CATEGORY_DICT, np.random.default_rng(2), 0.0)
    assert a[0, 0] != b[0, 0]  # ids differ from frame to frame


def test_noise_merge_split_miss():
    ids, _ = _toy_frame()
    out, segs = _noisy(_only(merge=1.0))
    assert len(np.unique(out[(ids == 5001) | (ids == 6001)])) == 1  # under-segmented into one thing
    assert segs[int(out[60, 30])].category_id == CATEGORY_BY_NAME["table"].id  # the larger one's class
    out, _ = _noisy(_only(split=1.0))
    assert len(np.unique(out[ids == 5001])) == 2 and len(np.unique(out[ids == 6001])) == 2
    out, _ = _noisy(_only(miss_small=1.0))
    assert np.all(out[ids == 9001] == 0) and np.all(out[ids != 9001] != 0)
    out, _ = _noisy(_only(miss_any=1.0, small_area=0.0))
    assert np.all(out[ids > 2000] == 0) and np.all(out[ids <= 2000] != 0)  # every thing missed, stuff kept


def test_noise_erodes_or_dilates_things():
    ids, _ = _toy_frame()
    grown = shrunk = 0
    for seed in range(6):
        out, _ = _noisy(_only(morph=1.0, morph_px=3.0), seed)
        for g, p in _main_pred(ids, out).items():
            if g < 5000:
                continue
            area, before = int((out == p).sum()), int((ids == g).sum())
            assert area != before
            grown += area > before
            shrunk += area < before and np.all(out[(ids == g) & (out != p)] == 0)  # eroded rim -> void
    assert grown and shrunk


def test_noise_class_confusion_flickers_between_plausible_classes():
    ids, _ = _toy_frame()
    seen = set()
    for seed in range(20):
        out, segs = _noisy(_only(confuse_thing=0.5), seed)
        seen.add(segs[int(out[80, 95])].category_id)
    chair = CATEGORY_BY_NAME["chair"].id
    assert chair in seen and len(seen) > 1
    assert seen <= {chair} | {CATEGORY_BY_NAME[n].id for n in CONFUSABLE["chair"]}


def test_noise_wobbles_boundaries():
    ids, _ = _toy_frame()
    out, _ = _noisy(_only(warp_px=3.0))
    assert _same_partition(ids[:10, :10], out[:10, :10])  # interiors keep their labels
    moved = ~_agree(ids, out)
    assert 0 < moved.mean() < 0.1
    edge = np.zeros(ids.shape, bool)  # pixels with a differently labelled 4-neighbour
    edge[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    edge[:, :-1] |= ids[:, 1:] != ids[:, :-1]
    edge[1:] |= ids[1:] != ids[:-1]
    edge[:-1] |= ids[1:] != ids[:-1]
    assert moved[~cv2.dilate(edge.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)].sum() == 0
    out, _ = _noisy(_only(boundary_void=1.0))
    void = out == 0
    assert void.sum() > 100 and not void[~edge].any()


def test_noise_spurious_segments_and_one_segment_per_stuff_class():
    ids, _ = _toy_frame()
    counts, true_scores, spurious_scores = [], [], []
    for seed in range(10):
        out, segs = _noisy(_only(spurious=3.0), seed)
        counts.append(len(segs) - 5)
        main = set(_main_pred(ids, out).values())
        for i, seg in segs.items():
            (true_scores if i in main else spurious_scores).append(seg.score)
    assert 15 < sum(counts) < 45  # Poisson(3) hallucinated segments per frame
    assert all(0.6 <= sc <= 1.0 for sc in true_scores)
    assert all(0.3 <= sc < 0.8 for sc in spurious_scores)  # a model is less sure of what it hallucinates
    # stuff keeps one segment per class even when a confusion makes two walls
    out, segs = _noisy(_only(confuse_stuff=1.0))
    cats = [s.category_id for s in segs.values() if not CATEGORY_DICT[s.category_id].isthing]
    assert len(cats) == len(set(cats))


def _main_pred(gt: np.ndarray, pred: np.ndarray) -> dict[int, int]:
    """gt id -> the predicted id covering most of that ground-truth segment."""
    out = {}
    for g in np.unique(gt).tolist():
        ids, counts = np.unique(pred[gt == g], return_counts=True)
        out[g] = int(ids[counts.argmax()])
    return out


def _agree(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Pixels whose predicted segment is the one that covers most of their ground-truth segment."""
    major = np.zeros_like(pred)
    for g, p in _main_pred(gt, pred).items():
        major[gt == g] = p
    return pred == major


def test_cli_noise_zero_writes_ground_truth_up_to_ids(tmp_path):
    out = tmp_path / "clean"
    assert main(["synth", str(out), "--frames", "3", "--size", "32x24", "--noise", "0"]) == 0
    with open_scene(out) as sc:
        for f in sc:
            assert _same_partition(f.gt_labels.ids, f.pseudo_labels.ids)
            assert np.array_equal(f.gt_labels.semantic(), f.pseudo_labels.semantic())


def test_default_noise_scores_well_below_ground_truth(scene):
    """On the rendered scene: PQ of the pseudo-labels far below 100, and falling with --noise."""
    sc = open_scene(scene)
    frames = [sc.frame(i) for i in range(FRAMES)]
    sc.close()
    pq = []
    for level in (0.0, 0.5, 1.0, 2.0):
        acc = PanopticAccumulator(CATEGORY_DICT)
        for f in frames:
            gt = f.gt_labels
            out, segs = pseudo_labels(gt.ids, gt.segments, CATEGORY_DICT, np.random.default_rng([7, f.index]), level)
            acc.update(gt, PanopticLabels(out, segs, CATEGORY_DICT))
        pq.append(acc.result()["pq"])
    assert pq[0] == pytest.approx(100.0)
    assert pq[0] > pq[1] > pq[2] > pq[3]
    assert pq[2] < 75
