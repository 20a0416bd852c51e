"""`evaluate_run` / `evaluate_labels` / `panotaichi eval` on a tiny Replica-layout scene."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from panotaichi.cli import main
from panotaichi.config import EvalConfig, ReaderConfig
from panotaichi.errors import InputError
from panotaichi.eval.report import evaluate_labels, evaluate_run, write_render
from panotaichi.geometry import make_pose, write_tum_trajectory
from panotaichi.io import open_scene
from panotaichi.io.labels import PanopticWriter
from panotaichi.types import Category, Segment
from tests.conftest import require_shared

W, H, N = 40, 32, 12
FX = 40.0
CATS = {1: Category(1, "wall", False), 2: Category(2, "chair", True), 3: Category(3, "table", True)}
WALL_ID = 500


def stripe_labels(world_x):
    """Stripes 0.25 m wide in world x: even stripes are wall (stuff), odd ones things with
    scene-wide ids. Stripe edges sit between pixel centres (see the camera path)."""
    stripe = np.floor((world_x + 2.005) / 0.25).astype(int)
    ids = np.where(stripe % 2 == 0, WALL_ID, stripe + 1)
    segs = {WALL_ID: Segment(WALL_ID, 1)}
    for i in np.unique(ids):
        if i != WALL_ID:
            segs[int(i)] = Segment(int(i), 2 if i % 4 == 0 else 3)
    return ids, segs


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """A wall 2 m in front of a camera sliding along x (0.05 m = 1 px per frame), Replica layout
    with panoptic_gt (scene-wide ids) and panoptic_pred (per-frame ids, one merged pair)."""
    root = tmp_path_factory.mktemp("scene")
    (root / "results").mkdir()
    (root / "cam_params.json").write_text(
        json.dumps(
            {"camera": {"w": W, "h": H, "fx": FX, "fy": FX, "cx": (W - 1) / 2, "cy": (H - 1) / 2, "scale": 6553.5}}
        )
    )
    gt = PanopticWriter(root / "panoptic_gt", CATS)
    pred = PanopticWriter(root / "panoptic_pred", CATS)
    rng = np.random.default_rng(0)
    lines = []
    for k in range(N):
        T = make_pose(np.eye(3), [0.05 * k, 0.0, 0.0])
        lines.append(" ".join(f"{v:.9f}" for v in T.ravel()))
        world_x = np.tile((np.arange(W) - (W - 1) / 2) / FX * 2.0 + 0.05 * k, (H, 1))
        color = np.stack(
            [
                128 + 100 * np.sin(world_x * 9),
                128 + 100 * np.cos(world_x * 5),
                np.tile(np.linspace(20, 230, H)[:, None], (1, W)),
            ],
            -1,
        ).astype(np.uint8)
        name = f"frame{k:06d}"
        cv2.imwrite(str(root / "results" / f"{name}.jpg"), color[..., ::-1])
        cv2.imwrite(str(root / "results" / f"depth{k:06d}.png"), np.full((H, W), 2 * 6553.5, np.uint16))
        ids, segs = stripe_labels(world_x)
        gt.write(name, ids, segs)
        # pseudo-labels: a fresh id for every segment in every frame (the wall stays one segment)
        perm = {i: (i if i == WALL_ID else 1000 + k * 50 + j) for j, i in enumerate(sorted(segs))}
        pids = np.vectorize(perm.get)(ids)
        pid_list = sorted(set(perm.values()))
        flip = rng.uniform(size=ids.shape) < 0.05
        pids = np.where(flip, rng.choice(pid_list, ids.shape), pids)
        pred.write(name, pids, {perm[i]: Segment(perm[i], s.category_id) for i, s in segs.items()})
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    gt.close()
    pred.close()
    return root


def write_run_from_gt(scene_dir, run_dir, size=None):
    """A run folder holding the ground truth itself: poses, labels, and the input as 'renders'."""
    cfg = ReaderConfig(size=size or "")
    with open_scene(scene_dir, cfg) as scene:
        labels = PanopticWriter(run_dir / "panoptic", CATS)
        stamps, poses = [], []
        for f in scene:
            stamps.append(f.timestamp)
            poses.append(f.pose_gt)
            labels.write(f.name, f.gt_labels.ids, f.gt_labels.segments)
            write_render(run_dir, f.name, f.color, f.depth)
        labels.close()
    write_tum_trajectory(run_dir / "trajectory.txt", stamps, poses)


def test_ground_truth_against_itself_is_perfect(scene_dir, tmp_path):
    write_run_from_gt(scene_dir, tmp_path)
    s = evaluate_run(tmp_path, scene_dir, progress=False)
    assert s["ate_rmse_cm"] < 1e-4 and s["ate_rmse_unaligned_cm"] < 1e-4 and s["ate_pairs"] == N
    assert s["pq"] == pytest.approx(100) and s["sq"] == pytest.approx(100) and s["rq"] == pytest.approx(100)
    assert s["miou"] == pytest.approx(100) and s["pq_scene"] == pytest.approx(100)
    assert s["id_consistency"] == pytest.approx(100) and s["id_consistency_pairs"] == N - 10
    assert s["psnr"] == float("inf") and s["ssim"] == pytest.approx(1.0) and s["depth_l1_cm"] == 0.0
    assert s["frames"] == N and s["label_frames"] == N


def test_pseudo_labels_score_below_ground_truth(scene_dir):
    gt = evaluate_labels(scene_dir, "gt", progress=False)
    pred = evaluate_labels(scene_dir, "pred", progress=False)
    assert gt["pq"] == pytest.approx(100) and gt["pq_scene"] == pytest.approx(100)
    # per-frame ids with 5% pixel noise: per-frame PQ stays high, scene-level things collapse
    assert 60 < pred["pq"] < 100 and pred["miou"] < 100
    assert pred["pq_th"] > 60 and pred["pq_scene_th"] == pytest.approx(0.0) and pred["pq_scene"] < 60
    assert pred["id_consistency"] < gt["id_consistency"]
    assert set(pred) >= {"miou", "pq", "sq", "rq", "pq_scene", "frames"}
    assert pred["frames"] == N and "per_class" not in pred
    rows = evaluate_labels(scene_dir, "pred", progress=False, per_class=True)["per_class"]
    assert set(rows) == {"wall", "chair", "table"}
    assert rows["wall"]["pq_scene"] > 80 and rows["chair"]["pq_scene"] == 0.0
    assert np.mean([r["iou"] for r in rows.values()]) == pytest.approx(pred["miou"])
    assert np.mean([r["pq"] for r in rows.values()]) == pytest.approx(pred["pq"])


def test_eval_every_and_auto_size(scene_dir, tmp_path):
    write_run_from_gt(scene_dir, tmp_path, size="20x16")
    s = evaluate_run(tmp_path, scene_dir, cfg_eval=EvalConfig(eval_every=3), progress=False)
    assert s["label_frames"] == 4 and s["frames"] == 4 and s["pq"] == pytest.approx(100)
    assert s["ate_pairs"] == N  # the trajectory is scored whole
    with pytest.raises(InputError, match="20x16 but the scene's frames are 40x32"):
        evaluate_run(tmp_path, scene_dir, ReaderConfig(size="40x32"), progress=False)


def test_only_what_exists_is_scored(scene_dir, tmp_path):
    with open_scene(scene_dir) as scene:
        stamps = [scene.frame(i).timestamp for i in range(len(scene))]
        poses = [scene.frame(i).pose_gt for i in range(len(scene))]
    poses = np.array(poses)
    poses[:, 0, 3] += 0.01 * np.arange(N)  # drift: 1 cm per frame along x
    write_tum_trajectory(tmp_path / "trajectory.txt", stamps, poses)
    s = evaluate_run(tmp_path, scene_dir, progress=False)
    assert set(s) == {
        "ate_rmse_cm",
        "ate_rmse_unaligned_cm",
        "ate_pairs",
        "step_error_max_cm",
        "step_error_rmse_cm",
        "frames",
    }
    # every step moved 1 cm too far along x
    assert s["step_error_max_cm"] == pytest.approx(1.0, rel=1e-6) and s["step_error_rmse_cm"] == pytest.approx(
        1.0, rel=1e-6
    )
    drift = 0.01 * np.arange(N) * 100
    assert s["ate_rmse_unaligned_cm"] == pytest.approx(np.sqrt(np.mean(drift**2)), rel=1e-6)
    # along the path the drift is a scale error, which a rigid alignment cannot absorb: what is
    # left is the drift about its mean
    assert s["ate_rmse_cm"] == pytest.approx(np.std(drift), rel=1e-6)


def test_cli_table_json_and_errors(scene_dir, tmp_path, capsys):
    write_run_from_gt(scene_dir, tmp_path)
    assert main(["eval", str(tmp_path), str(scene_dir), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pq"] == pytest.approx(100) and out["psnr"] is None  # inf -> null in strict JSON
    assert main(["eval", str(tmp_path), str(scene_dir)]) == 0
    table = capsys.readouterr().out
    assert "PQ scene-level" in table and "ATE RMSE" in table and "inf dB" in table and "step error, worst" in table
    assert main(["eval", "--labels-only", str(scene_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pq"] < 100
    assert main(["eval", "--labels-only", str(scene_dir), "--per-class"]) == 0
    assert "chair" in capsys.readouterr().out
    assert main(["eval", "--labels-only", str(tmp_path), str(scene_dir)]) == 2
    assert "expected SCENE_DIR with --labels-only" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "nope"), str(scene_dir)]) == 2
    assert "run folder not found" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["eval", str(empty), str(scene_dir)]) == 2
    assert "nothing to score" in capsys.readouterr().err


def test_run_labels_with_unknown_class_name_the_file(scene_dir, tmp_path):
    cats = dict(CATS)
    cats[9] = Category(9, "ghost", True)
    w = PanopticWriter(tmp_path / "panoptic", cats)
    w.write("frame000000", np.full((H, W), 7), {7: Segment(7, 9)})
    w.close()
    with pytest.raises(InputError, match="frame000000.png.*not in the label set"):
        evaluate_run(tmp_path, scene_dir, progress=False)


def test_real_replica_trajectory_scores_zero_against_itself(tmp_path):
    office = require_shared("replica-office0-sample", "office0")
    with open_scene(office) as scene:
        frames = [scene.frame(i) for i in range(len(scene))]
    write_tum_trajectory(tmp_path / "trajectory.txt", [f.timestamp for f in frames], [f.pose_gt for f in frames])
    s = evaluate_run(tmp_path, office, progress=False)
    assert s["ate_pairs"] == len(frames) and s["ate_rmse_cm"] < 1e-4 and s["ate_rmse_unaligned_cm"] < 1e-4


def test_real_7scenes_pseudo_label_id_consistency():
    kitchen = require_shared("7scenes-redkitchen", "panoptic_pred")
    s = evaluate_labels(kitchen.parent, "pred", ReaderConfig(max_frames=14), EvalConfig(id_gap=10), progress=False)
    # no label ground truth there: only the cross-view figures
    assert set(s) == {"id_consistency", "id_consistency_any", "id_consistency_pairs", "id_gap", "frames"}
    assert s["id_consistency_pairs"] == 4 and 50 < s["id_consistency_any"] <= s["id_consistency"] <= 100
