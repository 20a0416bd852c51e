"""Set prediction losses of MaskFormer: Hungarian matching, then CE + dice + sigmoid focal.

The N predicted regions are matched one-to-one to the frame's G target segments by the cost
w_ce * (-p(class)) + w_dice * dice + w_focal * focal (scipy's `linear_sum_assignment`); the
classifier learns the matched class for matched regions and no-object (down-weighted by
`no_object_weight`) for the rest; dice and focal losses train the matched masks. Both cost and
loss run on a random subset of the frame's labelled pixels, which keeps them cheap and
unbiased.

`Anchors` fix part of the assignment beforehand (regions bound to targets across views, see
the lifter): those pairs are not re-matched, and regions bound to something this view does not
show (`absent`) learn no class from it, only that their masks are empty at its pixels.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

FOCAL_ALPHA = 0.25  # MaskFormer's / RetinaNet's focal parameters
FOCAL_GAMMA = 2.0


class LossWeights(NamedTuple):
    ce: float = 1.0
    dice: float = 1.0
    focal: float = 20.0
    no_object: float = 0.1


class Anchors(NamedTuple):
    regions: np.ndarray  # (A,) regions bound to ...
    targets: np.ndarray  # (A,) ... these targets of the view
    absent: np.ndarray  # (B,) regions bound to nothing in the view


class MatchedLoss(NamedTuple):
    total: torch.Tensor
    ce: torch.Tensor
    dice: torch.Tensor
    focal: torch.Tensor
    regions: np.ndarray  # (G,) region matched to each target
    targets: np.ndarray  # (G,) target index, as returned by the solver


def _focal_elements(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Sigmoid focal loss per element; logits and targets broadcast to the same shape."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = FOCAL_ALPHA * targets + (1 - FOCAL_ALPHA) * (1 - targets)
    return a_t * ce * (1 - p_t) ** FOCAL_GAMMA


def dice_cost(mask_logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """mask_logits (P,N), targets (P,G) in {0,1} -> (N,G) dice loss of every pair."""
    p = torch.sigmoid(mask_logits)
    inter = p.T @ targets
    return 1 - (2 * inter + 1) / (p.sum(0)[:, None] + targets.sum(0)[None, :] + 1)


def focal_cost(mask_logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """mask_logits (P,N), targets (P,G) -> (N,G) mean focal loss of every pair over the P pixels.

    Per pixel the loss is pos if the target is 1, neg if 0: the sum over pixels is
    (pos - neg)^T t + sum(neg), one product instead of two."""
    p = torch.sigmoid(mask_logits)
    sp_neg = F.softplus(-mask_logits)  # -log p
    pos = FOCAL_ALPHA * (1 - p) ** FOCAL_GAMMA * sp_neg
    neg = (1 - FOCAL_ALPHA) * p**FOCAL_GAMMA * (sp_neg + mask_logits)  # -log(1 - p) = softplus(x)
    return ((pos - neg).T @ targets + neg.sum(0)[:, None]) / mask_logits.shape[0]


def _paired_dice(mask_logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """(P,G) logits and targets, column j against column j -> (G,) dice loss of each pair."""
    p = torch.sigmoid(mask_logits)
    return 1 - (2 * (p * targets).sum(0) + 1) / (p.sum(0) + targets.sum(0) + 1)


def _assign(cost: torch.Tensor, anchors: Anchors | None) -> tuple[np.ndarray, np.ndarray]:
    """(regions, targets) of the one-to-one assignment: the anchored pairs, then the Hungarian
    matching of the free regions to the remaining targets. cost (N,G)."""
    if anchors is None:
        return linear_sum_assignment(cost.cpu().numpy())
    n, g = cost.shape
    free_r = np.setdiff1d(np.arange(n), np.concatenate([anchors.regions, anchors.absent]))
    free_t = np.setdiff1d(np.arange(g), anchors.targets)
    rows, cols = linear_sum_assignment(cost.cpu().numpy()[np.ix_(free_r, free_t)])
    return np.concatenate([anchors.regions, free_r[rows]]), np.concatenate([anchors.targets, free_t[cols]])


def matched_loss(
    mask_logits: torch.Tensor,
    class_logits: torch.Tensor,
    targets: torch.Tensor,
    target_classes: torch.Tensor,
    w: LossWeights = LossWeights(),
    anchors: Anchors | None = None,
) -> MatchedLoss:
    """mask_logits (P,N) at P sampled pixels; class_logits (N,K+1); targets (P,G) {0,1} masks of
    the G target segments at those pixels; target_classes (G,) in [0,K); `anchors` the pairs fixed
    beforehand. Returns the weighted loss and its terms (each already multiplied by its weight)."""
    n, k1 = class_logits.shape
    dev = class_logits.device
    with torch.no_grad():
        prob = class_logits.softmax(-1)
        cost = (
            w.ce * -prob[:, target_classes]
            + w.dice * dice_cost(mask_logits, targets)
            + w.focal * focal_cost(mask_logits, targets)
        )
        rows, cols = _assign(cost, anchors)
    rows_t = torch.as_tensor(rows, dtype=torch.long, device=dev)
    cols_t = torch.as_tensor(cols, dtype=torch.long, device=dev)
    cls_target = torch.full((n,), k1 - 1, dtype=torch.long, device=dev)
    cls_target[rows_t] = target_classes[cols_t]
    absent = torch.as_tensor(np.zeros(0, np.int64) if anchors is None else anchors.absent, dtype=torch.long, device=dev)
    cls_target[absent] = -100  # cross_entropy's ignore_index: not in view is not no-object
    class_w = torch.ones(k1, device=dev)
    class_w[-1] = w.no_object
    if bool((cls_target >= 0).any()):
        ce = F.cross_entropy(class_logits, cls_target, weight=class_w)
    else:  # every region is bound to something out of view
        ce = class_logits.sum() * 0
    dice = focal = mask_logits.sum() * 0
    if len(rows):
        m = mask_logits[:, rows_t]  # (P,G') matched predictions, column j against target j
        t = targets[:, cols_t]
        dice = _paired_dice(m, t).mean()
        focal = _focal_elements(m, t).mean()
    if len(absent):  # their masks are empty here, a term of its own so the matched one keeps its scale
        m = mask_logits[:, absent]
        focal = focal + _focal_elements(m, torch.zeros_like(m)).mean()
    ce, dice, focal = w.ce * ce, w.dice * dice, w.focal * focal
    return MatchedLoss(ce + dice + focal, ce, dice, focal, rows, cols)
