"""Metrics against hand-computed cases and independent references (evo, direct formulas)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from panotaichi.eval.image import depth_l1, psnr, ssim
from panotaichi.eval.panoptic import (
    ConfusionAccumulator,
    IdConsistencyAccumulator,
    PanopticAccumulator,
    ScenePanopticAccumulator,
    id_agreement,
)
from panotaichi.eval.trajectory import associate, ate_rmse, step_errors, trajectory_errors, umeyama
from panotaichi.geometry import make_pose, read_tum_trajectory, write_tum_trajectory
from panotaichi.types import Category, PanopticLabels, Segment

CATS = {1: Category(1, "chair", True), 2: Category(2, "wall", False), 3: Category(3, "table", True)}


def labels(ids, segs, cats=CATS):
    """ids: nested list (H,W); segs: {id: category} or {id: (category, iscrowd)}."""
    out = {}
    for i, v in segs.items():
        cat, crowd = v if isinstance(v, tuple) else (v, False)
        out[i] = Segment(i, cat, crowd)
    return PanopticLabels(np.array(ids, np.int32), out, cats)


# --- trajectory ---------------------------------------------------------------------------


def random_trajectory(rng, n):
    t = np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)
    rots = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)).as_matrix()
    return np.stack([make_pose(R, p) for R, p in zip(rots, t)])


def test_associate_exact_nearest_and_unique():
    ref = np.array([0.0, 1.0, 2.0, 3.0])
    ie, ir = associate(np.array([0.0, 2.0, 5.0]), ref, max_diff=0.0)
    assert ie.tolist() == [0, 1] and ir.tolist() == [0, 2]
    # 1.004 and 0.997 both want stamp 1.0: 0.997, the closer, keeps it; 2.02 is too far.
    ie, ir = associate(np.array([1.004, 0.997, 2.02, 3.001]), ref[::-1], max_diff=0.01)
    assert ie.tolist() == [1, 3] and ir.tolist() == [2, 0]


def test_umeyama_recovers_random_se3_and_sim3():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=1).as_matrix()
    t = rng.normal(size=3)
    R_est, t_est, s = umeyama(src, src @ R.T + t)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t_est, t, atol=1e-10)
    assert s == 1.0
    R_est, t_est, s = umeyama(src, 2.5 * src @ R.T + t, with_scale=True)
    np.testing.assert_allclose([s], [2.5], atol=1e-10)
    np.testing.assert_allclose(R_est, R, atol=1e-10)


def test_ate_matches_evo_on_perturbed_trajectory(tmp_path):
    from evo.core import metrics as evo_metrics
    from evo.core import sync
    from evo.tools import file_interface

    rng = np.random.default_rng(3)
    gt = random_trajectory(rng, 120)
    offset = make_pose(Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix(), [1.0, -2.0, 0.5])
    est = offset @ gt
    est[:, :3, 3] += rng.normal(0, 0.02, (len(gt), 3))
    stamps = np.arange(len(gt)) / 30.0
    write_tum_trajectory(tmp_path / "gt.txt", stamps, gt)
    # Drop a few estimated frames and jitter the stamps, so association does real work.
    keep = np.setdiff1d(np.arange(len(gt)), [5, 6, 40])
    write_tum_trajectory(tmp_path / "est.txt", stamps[keep] + rng.uniform(-0.004, 0.004, len(keep)), est[keep])

    ref_traj = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    est_traj = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    ref_traj, est_traj = sync.associate_trajectories(ref_traj, est_traj, max_diff=0.01)
    est_traj.align(ref_traj, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref_traj, est_traj))
    evo_rmse = ape.get_statistic(evo_metrics.StatisticsType.rmse)

    t_ref, p_ref = read_tum_trajectory(tmp_path / "gt.txt")
    t_est, p_est = read_tum_trajectory(tmp_path / "est.txt")
    out = trajectory_errors(t_est, p_est, t_ref, p_ref, max_diff=0.01)
    assert out["pairs"] == len(keep)
    assert abs(out["ate_rmse_cm"] / 100 - evo_rmse) < 1e-6
    assert out["ate_rmse_unaligned_cm"] > 50  # the offset is metres
    assert 1.0 < out["ate_rmse_cm"] < 5.0  # ~2 cm noise per axis -> ~3.5 cm


def test_step_error_matches_evo_rpe_and_needs_no_alignment():
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    rng = np.random.default_rng(5)
    gt = random_trajectory(rng, 60)
    offset = make_pose(Rotation.from_euler("xyz", [10, 70, -30], degrees=True).as_matrix(), [3.0, 1.0, -2.0])
    np.testing.assert_allclose(step_errors(offset @ gt, gt), 0.0, atol=1e-9)  # a change of world frame
    est = offset @ gt
    est[:, :3, 3] += rng.normal(0, 0.01, (len(gt), 3))
    stamps = np.arange(len(gt), dtype=float)
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=1, delta_unit=evo_metrics.Unit.frames)
    rpe.process_data(
        (
            PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps),
            PoseTrajectory3D(poses_se3=list(est), timestamps=stamps),
        )
    )
    steps = step_errors(est, gt)
    assert steps.shape == (len(gt) - 1,)
    np.testing.assert_allclose(steps, rpe.error, rtol=1e-9, atol=1e-12)
    out = trajectory_errors(stamps, est, stamps, gt)
    assert out["step_error_max_cm"] == pytest.approx(100 * rpe.get_statistic(evo_metrics.StatisticsType.max))
    assert out["step_error_rmse_cm"] == pytest.approx(100 * rpe.get_statistic(evo_metrics.StatisticsType.rmse))


def test_one_jump_is_one_step_error():
    gt = random_trajectory(np.random.default_rng(6), 20)
    est = gt.copy()
    est[8:, :3, 3] += [0.0, 0.03, 0.0]  # the trajectory jumps 3 cm between frames 7 and 8
    steps = step_errors(est, gt)
    assert steps[7] == pytest.approx(0.03, rel=1e-9)
    np.testing.assert_allclose(np.delete(steps, 7), 0.0, atol=1e-12)


def test_ate_is_zero_for_identical_and_rms_not_mean():
    rng = np.random.default_rng(4)
    p = rng.normal(size=(10, 3))
    assert ate_rmse(p, p) < 1e-12
    q = p.copy()
    q[0, 0] += 3.0  # one error of 3 among 10: RMS sqrt(0.9) unaligned, mean would be 0.3
    assert ate_rmse(q, p, align=False) == pytest.approx(np.sqrt(9 / 10))


# --- images and depth ---------------------------------------------------------------------


def test_psnr_known_mse_and_mask():
    gt = np.zeros((4, 4, 3))
    pred = np.full((4, 4, 3), 0.1)
    assert psnr(pred, gt) == pytest.approx(20.0)
    mask = np.zeros((4, 4), bool)
    mask[0, 0] = True
    pred[1:, :] = 0.9
    assert psnr(pred, gt, mask) == pytest.approx(20.0)
    assert psnr(gt, gt) == float("inf")


def ssim_direct(x, y):
    """SSIM by its definition: explicit Gaussian-weighted statistics of every full window."""
    g = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01**2, 0.03**2
    vals = []
    for i in range(x.shape[0] - 10):
        for j in range(x.shape[1] - 10):
            a, b = x[i : i + 11, j : j + 11], y[i : i + 11, j : j + 11]
            ma, mb = (w * a).sum(), (w * b).sum()
            va, vb = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum()
            cov = (w * (a - ma) * (b - mb)).sum()
            vals.append((2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
    return np.mean(vals)


def test_ssim_identical_and_direct_formula():
    rng = np.random.default_rng(5)
    x = rng.uniform(size=(14, 13, 3))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    assert ssim(x, x) == pytest.approx(1.0, abs=1e-12)
    want = np.mean([ssim_direct(x[..., c], y[..., c]) for c in range(3)])
    assert ssim(x, y) == pytest.approx(want, abs=1e-9)
    assert ssim(x[..., 0], y[..., 0]) == pytest.approx(ssim_direct(x[..., 0], y[..., 0]), abs=1e-9)
    assert ssim(x, y) < 0.95


def test_depth_l1_counts_empty_render_pixels():
    gt = np.array([[1.0, 2.0], [0.0, 4.0]])
    pred = np.array([[1.5, 0.0], [9.0, 4.0]])  # pixel (1,0) has no GT: ignored
    assert depth_l1(pred, gt) == pytest.approx((0.5 + 2.0 + 0.0) / 3)
    assert np.isnan(depth_l1(pred, np.zeros((2, 2))))


# --- mIoU ---------------------------------------------------------------------------------


def test_miou_one_confusion_over_frames_void_and_absent_classes():
    acc = ConfusionAccumulator([1, 2, 3, 7])  # class 7 never appears: excluded
    # frame 1: gt [1 1 2 -1], pred [1 2 2 3]; frame 2: gt [2 2 1 1], pred [2 -1 1 1]
    acc.update(np.array([[1, 1, 2, -1]]), np.array([[1, 2, 2, 3]]))
    acc.update(np.array([[2, 2, 1, 1]]), np.array([[2, -1, 1, 1]]))
    # class 1: tp 3, fn 1 (pred 2) -> 3/4; class 2: tp 2, fp 1, fn 1 (void pred) -> 2/4;
    # class 3 predicted only on void gt -> ignored, so absent -> excluded.
    assert acc.iou() == {1: pytest.approx(0.75), 2: pytest.approx(0.5)}
    assert acc.miou() == pytest.approx(62.5)


# --- PQ -----------------------------------------------------------------------------------


def test_pq_hand_computed_two_frames():
    acc = PanopticAccumulator(CATS)
    # frame A: chair IoU 3/4 -> TP; wall 6/7 -> TP
    acc.update(
        labels([[1, 1, 1, 1, 2, 2, 2, 2, 2, 2]], {1: 1, 2: 2}), labels([[5, 5, 5, 6, 6, 6, 6, 6, 6, 6]], {5: 1, 6: 2})
    )
    # frame B: chair IoU exactly 0.5 -> no match: FN + FP; wall 6/8 -> TP
    acc.update(
        labels([[1, 1, 1, 1, 2, 2, 2, 2, 2, 2]], {1: 1, 2: 2}), labels([[7, 7, 8, 8, 8, 8, 8, 8, 8, 8]], {7: 1, 8: 2})
    )
    r = acc.result()
    assert r["per_class"][1] == {
        "pq": pytest.approx(37.5),
        "sq": pytest.approx(75.0),
        "rq": pytest.approx(50.0),
        "tp": 1,
        "fp": 1,
        "fn": 1,
    }
    wall_sq = 100 * (6 / 7 + 0.75) / 2
    assert r["per_class"][2]["pq"] == pytest.approx(wall_sq)
    assert r["pq"] == pytest.approx((37.5 + wall_sq) / 2)
    assert r["pq_th"] == pytest.approx(37.5) and r["pq_st"] == pytest.approx(wall_sq)
    assert r["sq"] == pytest.approx((75 + wall_sq) / 2) and r["rq"] == pytest.approx(75.0)
    assert r["classes"] == 2 and r["frames"] == 2


def test_pq_void_pixels_leave_the_union():
    acc = PanopticAccumulator(CATS)
    # gt void on cols 0-1; pred chair covers cols 0-4: inter 3, union 5+4-3-2 = 4 -> IoU 0.75.
    # Without the void rule the union would be 6 and IoU 0.5 (no match).
    acc.update(
        labels([[0, 0, 1, 1, 1, 1, 2, 2, 2, 2]], {1: 1, 2: 2}),
        labels([[9, 9, 9, 9, 9, 10, 10, 10, 10, 10]], {9: 1, 10: 2}),
    )
    # a prediction lying wholly on void is neither TP nor FP
    acc.update(labels([[0, 0, 0, 2, 2]], {2: 2}), labels([[4, 4, 4, 2, 2]], {4: 3, 2: 2}))
    r = acc.result()
    assert r["per_class"][1] == {
        "pq": pytest.approx(75.0),
        "sq": pytest.approx(75.0),
        "rq": pytest.approx(100.0),
        "tp": 1,
        "fp": 0,
        "fn": 0,
    }
    assert 3 not in r["per_class"]
    assert r["per_class"][2]["tp"] == 2


def test_pq_crowd_regions():
    acc = PanopticAccumulator(CATS)
    # gt crowd chair (id 3) on cols 0-4, chair id 1 on cols 5-9. Pred: chair 11 on cols 0-3
    # (inside the crowd: ignored), chair 12 on cols 5-9 (TP). The crowd itself is never a FN.
    acc.update(
        labels([[3, 3, 3, 3, 3, 1, 1, 1, 1, 1]], {3: (1, True), 1: 1}),
        labels([[11, 11, 11, 11, 0, 12, 12, 12, 12, 12]], {11: 1, 12: 1}),
    )
    c = acc.result()["per_class"][1]
    assert (c["tp"], c["fp"], c["fn"]) == (1, 0, 0)


def pq_reference(pairs_of_frames, categories):
    """panopticapi's pq_compute_single_core, transcribed loop by loop for the test."""
    stats = {c: [0, 0, 0, 0.0] for c in categories}  # tp fp fn iou
    for gt, pred in pairs_of_frames:
        g, p = gt.ids.ravel(), pred.ids.ravel()
        gt_area = {i: int((g == i).sum()) for i in gt.segments if (g == i).any()}
        pr_area = {i: int((p == i).sum()) for i in pred.segments if (p == i).any()}
        inter = {}
        for a, b in zip(g.tolist(), p.tolist()):
            inter[(a, b)] = inter.get((a, b), 0) + 1
        gm, pm = set(), set()
        for (a, b), n in inter.items():
            if a == 0 or b == 0 or gt.segments[a].iscrowd:
                continue
            if gt.segments[a].category_id != pred.segments[b].category_id:
                continue
            union = pr_area[b] + gt_area[a] - n - inter.get((0, b), 0)
            iou = n / union
            if iou > 0.5:
                s = stats[gt.segments[a].category_id]
                s[0] += 1
                s[3] += iou
                gm.add(a)
                pm.add(b)
        crowd = {}
        for a in gt_area:
            if gt.segments[a].iscrowd:
                crowd[gt.segments[a].category_id] = a
            elif a not in gm:
                stats[gt.segments[a].category_id][2] += 1
        for b in pr_area:
            if b in pm:
                continue
            cat = pred.segments[b].category_id
            ign = inter.get((0, b), 0) + (inter.get((crowd[cat], b), 0) if cat in crowd else 0)
            if ign / pr_area[b] <= 0.5:
                stats[cat][1] += 1
    pqs = []
    for tp, fp, fn, iou in stats.values():
        if tp + fp + fn:
            pqs.append(iou / (tp + 0.5 * fp + 0.5 * fn))
    return 100 * np.mean(pqs)


def random_labels(rng, H, W, n, classes, crowd_p=0.0):
    """Blocky random segmentation with ids 0..n (0 void) and random classes."""
    coarse = rng.integers(0, n + 1, (H // 4 + 1, W // 4 + 1))
    ids = np.kron(coarse, np.ones((4, 4), int))[:H, :W]
    noise = rng.uniform(size=(H, W)) < 0.1
    ids = np.where(noise, rng.integers(0, n + 1, (H, W)), ids)
    segs = {int(i): (int(rng.choice(classes)), bool(rng.uniform() < crowd_p)) for i in range(1, n + 1)}
    return labels(ids, segs)


def test_pq_agrees_with_panopticapi_transcription_on_random_frames():
    rng = np.random.default_rng(7)
    frames = []
    for _ in range(6):
        gt = random_labels(rng, 24, 32, 6, [1, 2, 3], crowd_p=0.15)
        # a prediction that overlaps gt well: gt ids shifted by 20 with some re-labelling noise
        pred_ids = np.where(gt.ids > 0, gt.ids + 20, 0)
        flip = rng.uniform(size=gt.ids.shape) < 0.2
        pred_ids = np.where(flip, rng.integers(20, 28, gt.ids.shape), pred_ids)
        a, b = rng.choice(np.arange(1, 7), 2, replace=False)
        pred_ids[gt.ids == a] = b + 20  # under-segmentation: segment a merged into b
        psegs = {
            i: (gt.segments[i - 20].category_id if i - 20 in gt.segments else int(rng.choice([1, 2, 3])))
            for i in range(20, 28)
        }
        frames.append((gt, labels(pred_ids, psegs)))
    acc = PanopticAccumulator(CATS)
    for gt, pred in frames:
        acc.update(gt, pred)
    got = acc.result()["pq"]
    assert got == pytest.approx(pq_reference(frames, CATS), abs=1e-9)
    assert 10 < got < 95  # the case is neither trivial nor hopeless


def test_scene_pq_needs_ids_consistent_across_frames():
    per_frame, scene, scene_same = (
        PanopticAccumulator(CATS),
        ScenePanopticAccumulator(CATS),
        ScenePanopticAccumulator(CATS),
    )
    base = np.kron(np.arange(12).reshape(3, 4), np.ones((8, 8), int))  # 12 segments, 24x32
    gt_segs = {i: (1 if i < 6 else 3) for i in range(1, 12)}  # chairs and tables
    gt_segs[12] = 2
    gt_ids = np.where(base == 0, 12, base)  # the wall where base is 0
    gt = labels(gt_ids, gt_segs)
    for f in range(5):
        lut = np.zeros(13, int)
        lut[1:] = 100 + (np.arange(1, 13) + f) % 12  # every frame gives each object a new id
        pred = labels(lut[gt_ids], {int(lut[i]): gt_segs[i] for i in gt_segs})
        per_frame.update(gt, pred)
        scene.update(gt, pred)
        scene_same.update(gt, gt)
    assert per_frame.result()["pq"] == pytest.approx(100.0)
    r = scene.result()
    # Each predicted thing id covers a fifth of each of five gt objects -> no thing matches; the
    # wall is stuff, keyed by class, so it still matches.
    assert r["pq_th"] == pytest.approx(0.0)
    assert r["per_class"][2]["pq"] == pytest.approx(100.0)
    assert scene_same.result()["pq"] == pytest.approx(100.0)
    assert scene.result()["frames"] == 5


def test_scene_pq_equals_per_frame_pq_for_one_frame():
    rng = np.random.default_rng(9)
    gt = random_labels(rng, 20, 20, 5, [1, 2, 3], crowd_p=0.2)
    pred = random_labels(rng, 20, 20, 5, [1, 2, 3])
    # make stuff one segment per class in both, as scene PQ assumes
    a, b = PanopticAccumulator(CATS), ScenePanopticAccumulator(CATS)
    for lab in (gt, pred):
        wall = [i for i, s in lab.segments.items() if s.category_id == 2]
        for i in wall[1:]:
            lab.ids[lab.ids == i] = wall[0]
            del lab.segments[i]
    a.update(gt, pred)
    b.update(gt, pred)
    assert b.result()["pq"] == pytest.approx(a.result()["pq"])


def test_pq_rejects_unknown_category():
    acc = PanopticAccumulator(CATS)
    with pytest.raises(ValueError, match="not in the label set"):
        acc.update(labels([[1]], {1: 1}), labels([[1]], {1: 99}))


# --- id consistency -----------------------------------------------------------------------


def test_id_consistency_consistent_and_relabelled():
    H, W = 40, 60
    K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
    # A fronto-parallel wall at 2 m with a vertical stripe pattern of 6 instances in world x.
    rng = np.random.default_rng(10)
    poses, depths, world_x = [], [], []
    for k in range(8):
        poses.append(make_pose(np.eye(3), [0.08 * k, 0.0, 0.0]))  # 3 frames = 6 px exactly
        depths.append(np.full((H, W), 2.0))
        cols = np.arange(W)
        world_x.append(np.tile((cols - K[0, 2]) / K[0, 0] * 2.0 + 0.08 * k, (H, 1)))
    # stripe edges never fall on a pixel centre, so rounding cannot flip a label
    consistent = [np.digitize(x, np.linspace(-1.21, 1.79, 7)) + 1 for x in world_x]
    acc_c = IdConsistencyAccumulator(K, gap=3)
    acc_r = IdConsistencyAccumulator(K, gap=3)
    for ids, d, T in zip(consistent, depths, poses):
        acc_c.update(ids, d, T)
        # per-frame random ids (a permutation is still perfectly consistent after matching) ...
        perm = rng.permutation(20)[: ids.max() + 1] + 1
        relabelled = perm[ids]
        # ... plus 30% of pixels flipped to random ids: that is inconsistency matching can't undo
        noise = rng.uniform(size=ids.shape) < 0.3
        relabelled = np.where(noise, rng.integers(1, 21, ids.shape), relabelled)
        acc_r.update(relabelled, d, T)
    rc, rr = acc_c.result(), acc_r.result()
    assert rc["pairs"] == 5 and rc["share"] == pytest.approx(1.0) and rc["share_any"] == pytest.approx(1.0)
    # An object missed (void) in every other view: the ids that remain still agree, but
    # share_any counts the pixels it leaves unlabelled in one view of a pair.
    acc_v = IdConsistencyAccumulator(K, gap=3)
    for k, (ids, d, T) in enumerate(zip(consistent, depths, poses)):
        acc_v.update(np.where((ids == 4) & (k % 2 == 1), 0, ids), d, T)
    rv = acc_v.result()
    assert rv["share"] == pytest.approx(1.0) and 0.7 < rv["share_any"] < 0.95
    assert 0.4 < rr["share"] < 0.8

    # An occluder 1 m from the camera over columns 0-9, labelled with an id that changes every
    # frame: the wall behind it is not co-visible, so it cannot count as a disagreement. Frame 4
    # is missing: its two pairs drop, the others stay.
    acc_o = IdConsistencyAccumulator(K, gap=3)
    for k, (ids, d, T) in enumerate(zip(consistent, depths, poses)):
        if k == 4:
            continue
        ids, d = ids.copy(), d.copy()
        ids[:, :10], d[:, :10] = 1 + 2 * (k % 3), 1.0
        acc_o.update(ids, d, T, index=k)
    ro = acc_o.result()
    assert ro["pairs"] == 3 and ro["share"] == pytest.approx(1.0)
    acc_n = IdConsistencyAccumulator(K, gap=3, rel_tol=1.0)  # depth test off: occluded pixels count
    for k, (ids, d, T) in enumerate(zip(consistent, depths, poses)):
        ids, d = ids.copy(), d.copy()
        ids[:, :10], d[:, :10] = 1 + 2 * (k % 3), 1.0
        acc_n.update(ids, d, T)
    assert acc_n.result()["share"] < 0.97


def test_id_agreement_is_permutation_invariant():
    a = np.array([1, 1, 2, 2, 3, 0])
    b = np.array([7, 7, 9, 9, 8, 5])
    assert id_agreement(a, b) == (5, 5)
    assert id_agreement(a, np.array([7, 7, 7, 7, 8, 5])) == (3, 5)
