"""Set prediction losses of MaskFormer: Hungarian matching, then CE + dice + sigmoid focal.

The N predicted regions are matched one-to-one to the frame's G target segments by the cost
w_ce * (-p(class)) + w_dice * dice + w_focal * focal (scipy's `linear_sum_assignment`); the
classifier learns the matched class for matched regions and no-object (down-weighted by
`no_object_weight`) for the rest; dice and focal losses train the matched masks. Both cost and
loss run on a random subset of the frame's labelled pixels, which keeps them cheap and
unbiased.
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


def matched_loss(
    mask_logits: torch.Tensor,
    class_logits: torch.Tensor,
    targets: torch.Tensor,
    target_classes: torch.Tensor,
    w: LossWeights = LossWeights(),
) -> MatchedLoss:
    """mask_logits (P,N) at P sampled pixels; class_logits (N,K+1); targets (P,G) {0,1} masks of
    the G target segments at those pixels; target_classes (G,) in [0,K). Returns the weighted loss
    and its terms (each already multiplied by its weight)."""
    n, k1 = class_logits.shape
    with torch.no_grad():
        prob = class_logits.softmax(-1)
        cost = (
            w.ce * -prob[:, target_classes]
            + w.dice * dice_cost(mask_logits, targets)
            + w.focal * focal_cost(mask_logits, targets)
        )
        rows, cols = linear_sum_assignment(cost.cpu().numpy())
    rows_t = torch.as_tensor(rows, dtype=torch.long, device=class_logits.device)
    cols_t = torch.as_tensor(cols, dtype=torch.long, device=class_logits.device)
    cls_target = torch.full((n,), k1 - 1, dtype=torch.long, device=class_logits.device)
    cls_target[rows_t] = target_classes[cols_t]
    class_w = torch.ones(k1, device=class_logits.device)
    class_w[-1] = w.no_object
    ce = F.cross_entropy(class_logits, cls_target, weight=class_w)
    if len(rows):
        m = mask_logits[:, rows_t]  # (P,G') matched predictions, column j against target j
        t = targets[:, cols_t]
        dice = _paired_dice(m, t).mean()
        focal = _focal_elements(m, t).mean()
    else:
        dice = focal = mask_logits.sum() * 0
    ce, dice, focal = w.ce * ce, w.dice * dice, w.focal * focal
    return MatchedLoss(ce + dice + focal, ce, dice, focal, rows, cols)
