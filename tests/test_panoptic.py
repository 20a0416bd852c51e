"""Panoptic head, Hungarian-matched losses and MaskFormer inference on small hand cases."""

import numpy as np
import torch

from panotaichi.panoptic import LossWeights, PanopticHead, matched_loss, panoptic_inference, stuff_id
from panotaichi.panoptic.matching import Anchors, dice_cost, focal_cost


def test_head_shapes():
    head = PanopticHead(num_classes=7, num_regions=12, hidden=16)
    mask_logits, class_logits = head(torch.rand(100, 3))
    assert mask_logits.shape == (100, 12) and class_logits.shape == (12, 8)


def _case(seed=0, p=300, n=6, g=3, k=4):
    rng = np.random.default_rng(seed)
    seg = rng.integers(0, g, p)
    targets = torch.zeros(p, g)
    targets[torch.arange(p), torch.from_numpy(seg)] = 1.0
    classes = torch.tensor(rng.choice(k, g, replace=False))
    return targets, classes, n, k


def _perfect(targets, classes, n, k, regions):
    """Predictions where region regions[j] is exactly target j and the other regions are empty."""
    mask_logits = torch.full((targets.shape[0], n), -30.0)
    class_logits = torch.full((n, k + 1), -30.0)
    class_logits[:, k] = 30.0
    for j, r in enumerate(regions):
        mask_logits[:, r] = torch.where(targets[:, j] > 0, 30.0, -30.0)
        class_logits[r, k] = -30.0
        class_logits[r, classes[j]] = 30.0
    return mask_logits, class_logits


def test_perfect_prediction_has_near_zero_loss_and_is_matched():
    targets, classes, n, k = _case()
    regions = [4, 0, 2]
    loss = matched_loss(*_perfect(targets, classes, n, k, regions), targets, classes)
    assert float(loss.dice) < 1e-2 and float(loss.focal) < 1e-6 and float(loss.ce) < 1e-6
    assert dict(zip(loss.targets.tolist(), loss.regions.tolist())) == {0: 4, 1: 0, 2: 2}
    wrong = matched_loss(*_perfect(targets, classes[[1, 2, 0]], n, k, regions), targets, classes)
    assert float(wrong.ce) > 1.0  # right masks, wrong classes: CE notices


def test_matched_loss_is_invariant_to_region_permutation():
    targets, classes, n, k = _case(1)
    torch.manual_seed(0)
    mask_logits, class_logits = torch.randn(targets.shape[0], n) * 3, torch.randn(n, k + 1)
    perm = torch.randperm(n)
    w = LossWeights()
    a = matched_loss(mask_logits, class_logits, targets, classes, w)
    b = matched_loss(mask_logits[:, perm], class_logits[perm], targets, classes, w)
    torch.testing.assert_close(a.total, b.total)
    assert sorted(perm[b.regions].tolist()) == sorted(a.regions.tolist())


def test_anchored_pairs_are_kept_and_absent_regions_learn_only_empty_masks():
    targets, classes, n, k = _case(6)
    mask_logits, class_logits = _perfect(targets, classes, n, k, [4, 0, 2])
    mask_logits.requires_grad_(True)
    class_logits.requires_grad_(True)
    # target 0 bound to region 1 although region 4 predicts it perfectly; region 5 is bound to
    # something out of view
    anchors = Anchors(np.array([1]), np.array([0]), np.array([5]))
    loss = matched_loss(mask_logits, class_logits, targets, classes, anchors=anchors)
    assert dict(zip(loss.targets.tolist(), loss.regions.tolist())) == {0: 1, 1: 0, 2: 2}
    assert float(loss.dice) > 0.3  # region 1's empty mask against target 0
    loss.total.backward()
    assert float(class_logits.grad[5].abs().max()) == 0.0  # out of view is not no-object
    assert float(class_logits.grad[3].abs().max()) > 0.0  # a free unmatched region is
    # region 5 fires everywhere: its out-of-view mask is pushed down at every pixel
    mask_logits = torch.full_like(mask_logits, -30.0)
    mask_logits[:, 5] = 2.0
    mask_logits.requires_grad_(True)
    matched_loss(mask_logits, class_logits.detach(), targets, classes, anchors=anchors).total.backward()
    assert bool((mask_logits.grad[:, 5] > 0).all())


def test_costs_match_direct_formulas():
    targets, classes, n, _ = _case(2, p=50, n=3, g=2)
    logits = torch.randn(50, n)
    p = torch.sigmoid(logits)
    for i in range(n):
        for j in range(2):
            t = targets[:, j]
            dice = 1 - (2 * (p[:, i] * t).sum() + 1) / (p[:, i].sum() + t.sum() + 1)
            pt = p[:, i] * t + (1 - p[:, i]) * (1 - t)
            at = 0.25 * t + 0.75 * (1 - t)
            focal = (-at * (1 - pt) ** 2 * torch.log(pt)).mean()
            torch.testing.assert_close(dice_cost(logits, targets)[i, j], dice)
            torch.testing.assert_close(focal_cost(logits, targets)[i, j], focal, rtol=1e-4, atol=1e-6)


def _direct_dice_focal(logits, t):
    p = torch.sigmoid(logits.double())
    t = t.double()
    dice = 1 - (2 * (p * t).sum() + 1) / (p.sum() + t.sum() + 1)
    pt = p * t + (1 - p) * (1 - t)
    focal = (-(0.25 * t + 0.75 * (1 - t)) * (1 - pt) ** 2 * torch.log(pt)).mean()
    return dice, focal


def test_loss_terms_match_direct_formulas_on_the_matched_pairs():
    targets, classes, n, k = _case(4, p=300, n=6, g=3)
    mask_logits, class_logits = 4 * torch.randn(300, n), torch.randn(n, k + 1)
    w = LossWeights(ce=1.0, dice=1.0, focal=1.0)
    loss = matched_loss(mask_logits, class_logits, targets, classes, w)
    assert len(loss.regions) == 3
    pairs = [_direct_dice_focal(mask_logits[:, r], targets[:, c]) for r, c in zip(loss.regions, loss.targets)]
    torch.testing.assert_close(float(loss.dice), float(sum(d for d, _ in pairs) / 3), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(float(loss.focal), float(sum(f for _, f in pairs) / 3), rtol=1e-5, atol=1e-6)


def test_focal_cost_is_finite_for_confident_logits():
    targets, _, n, _ = _case(5, p=40, n=3, g=2)
    logits = torch.tensor([-60.0, 0.0, 60.0]).repeat(40, 1)
    cost = focal_cost(logits, targets)
    assert bool(torch.isfinite(cost).all())
    # a confident right answer costs nothing, a confident wrong one alpha-weighted |x| per pixel
    t = targets[:, 0]
    wrong = (0.25 * 60.0 * (t == 1).sum() + 0.0) / 40  # logit -60 on positives: -log p = 60
    torch.testing.assert_close(float(cost[0, 0]), float(wrong), rtol=1e-5, atol=1e-5)


def test_loss_trains_head_to_targets():
    targets, classes, n, k = _case(3, p=400, n=8, g=3)
    emb = torch.randn(3, 3)[targets.argmax(1)] + 0.05 * torch.randn(400, 3)  # one embedding per segment
    torch.manual_seed(0)
    head = PanopticHead(k, n, 16)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(200):
        loss = matched_loss(*head(emb), targets, classes)
        first = loss.total.item() if first is None else first
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    assert float(loss.total) < 0.1 * first and float(loss.dice) < 0.05


CLASS_IDS = [1, 2, 5, 6]  # wall, floor (stuff), table, chair (things)
ISTHING = [False, False, True, True]


def _logits_for(n, entries):
    """class logits (n,5): region -> (class index, confidence); others no-object."""
    cl = torch.full((n, 5), -10.0)
    cl[:, 4] = 10.0
    for r, (c, conf) in entries.items():
        cl[r] = -10.0
        cl[r, c] = np.log(conf / (1 - conf)) if conf < 1 else 10.0
        cl[r, 4] = 0.0 if conf < 1 else -10.0
    return cl


def test_inference_rules():
    n, p = 6, 100
    ml = torch.full((p, n), -10.0)
    ml[:40, 0] = 10.0  # region 0: table, confident
    ml[40:60, 1] = 10.0  # region 1: wall
    ml[60:80, 2] = 10.0  # region 2: wall too -> merges with region 1
    ml[80:100, 3] = 10.0  # region 3: chair, low confidence -> dropped
    ml[:50, 4] = 8.0  # region 4: chair covering mostly region 0's pixels -> dropped (overlap)
    cl = _logits_for(n, {0: (2, 1.0), 1: (0, 1.0), 2: (0, 1.0), 3: (3, 0.3), 4: (3, 0.9)})
    ids, segs = panoptic_inference(ml, cl, CLASS_IDS, ISTHING, 0.5, 0.8)
    assert (ids[:40] == 1).all()  # thing id = region index + 1
    wall = stuff_id(n, 0)
    assert (ids[40:80] == wall).all() and segs[wall].category_id == 1  # one segment per stuff class
    assert (ids[80:] == 0).all()  # low-confidence region dropped -> void
    assert set(segs) == {1, wall} and segs[1].category_id == 5
    valid = torch.ones(p, dtype=torch.bool)
    valid[:10] = False  # nothing rendered there
    ids, _ = panoptic_inference(ml, cl, CLASS_IDS, ISTHING, 0.5, 0.8, valid)
    assert (ids[:10] == 0).all() and (ids[10:40] == 1).all()
    ids, segs = panoptic_inference(ml, cl, CLASS_IDS, ISTHING, 0.5, 0.8, min_pixels=25)
    assert (ids[40:80] == 0).all() and set(segs) == {1}  # each wall region holds 20 pixels: too small


def test_stuff_masks_are_averaged_before_pixels_are_assigned():
    # a 12x12 wall (region 0) with a second stuff region (floor, 1) on 6 scattered pixels and a
    # 2x2 table (region 2): averaged over 3x3 pixels, the speckle goes back to the wall; the
    # table, a thing, is left as it is
    h = w = 12
    ml = torch.full((h * w, 4), -10.0)
    ml[:, 0] = 2.0
    speckle = [(1, 1), (3, 8), (5, 4), (8, 2), (9, 9), (10, 5)]
    for r, c in speckle:
        ml[r * w + c, 1] = 6.0
    for r, c in [(6, 6), (6, 7), (7, 6), (7, 7)]:
        ml[r * w + c, 2] = 10.0
    cl = _logits_for(4, {0: (0, 1.0), 1: (1, 1.0), 2: (2, 1.0)})
    ids, segs = panoptic_inference(ml, cl, CLASS_IDS, ISTHING, 0.5, 0.5)
    assert {segs[int(ids[r * w + c])].category_id for r, c in speckle} == {CLASS_IDS[1]}
    ids, segs = panoptic_inference(ml, cl, CLASS_IDS, ISTHING, 0.5, 0.5, stuff_radius=1, shape=(h, w))
    assert {segs[int(ids[r * w + c])].category_id for r, c in speckle} == {CLASS_IDS[0]}
    table = ids.reshape(h, w)[6:8, 6:8]
    assert (table == 3).all() and segs[3].category_id == CLASS_IDS[2]
    assert set(segs) == {3, stuff_id(4, 0)}


def test_balanced_sampling_draws_segments_by_the_square_root_of_their_area():
    from panotaichi.panoptic.sampling import balanced_pick, mixed_pick, mixed_tile_weights, tile_weights

    gen = torch.Generator().manual_seed(0)
    segment = torch.cat([torch.zeros(5000, dtype=torch.long), torch.ones(320, dtype=torch.long), torch.full((40,), 2)])
    pick = balanced_pick(segment, 600, gen)
    counts = torch.bincount(segment[pick], minlength=3).tolist()
    assert len(pick) == 600 and len(set(pick.tolist())) == 600
    # shares ~ sqrt(5000) : sqrt(320) : sqrt(40) = 70.7 : 17.9 : 6.3, the last capped at its 40 pixels;
    # uniform draws would give the 40-pixel segment about 4 of 600
    assert counts[2] == 40 and abs(counts[0] / counts[1] - (5000 / 320) ** 0.5) < 0.05
    assert len(balanced_pick(segment[:100], 600, gen)) == 100
    # half by segment, half uniformly from what that left
    pick = mixed_pick(segment, 600, 0.5, gen)
    counts = torch.bincount(segment[pick], minlength=3).tolist()
    assert len(set(pick.tolist())) == 600 and counts[2] >= 40 * 300 / 600 and counts[0] > counts[1] > counts[2]
    # tiles 0-3 hold segment 0 (400 pixels each), tile 4 segment 1 (100 pixels): weights sqrt(1600) : sqrt(100)
    tile = torch.cat([torch.arange(4).repeat_interleave(400), torch.full((100,), 4)])
    seg = torch.cat([torch.zeros(1600, dtype=torch.long), torch.ones(100, dtype=torch.long)])
    w = tile_weights(tile, seg, torch.arange(5), 2)
    assert torch.allclose(w, torch.tensor([10.0, 10.0, 10.0, 10.0, 10.0]))
    mixed = mixed_tile_weights(torch.tensor([5.0, 5.0, 5.0, 5.0, 20.0]), 0.5)  # 0.1 uniform + 0.5 * w / 40
    assert torch.allclose(mixed, torch.tensor([0.1625, 0.1625, 0.1625, 0.1625, 0.35]))
