"""Label metrics: mIoU from one confusion matrix over all pixels; PQ/SQ/RQ as panopticapi computes
them (per-frame matching), the scene-level PQ (one matching over the whole sequence) and the
cross-view id consistency of instance ids.

The accumulators take one frame at a time and keep only per-class or per-segment counts, never
the frames themselves.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from panotaichi.types import Category, PanopticLabels


class ConfusionAccumulator:
    """One confusion matrix over all pixels of all frames, for mIoU.

    Classes are the given category ids. A ground-truth pixel that is void (-1) or of an unknown
    class is ignored; a prediction that is void or unknown at a labelled pixel is a miss of the
    ground-truth class (it lands in an extra 'none' column).
    """

    def __init__(self, category_ids):
        self.ids = np.array(sorted(int(c) for c in category_ids), dtype=np.int64)
        k = len(self.ids)
        self.matrix = np.zeros((k, k + 1), dtype=np.int64)  # rows: gt class, cols: pred class | none

    def _index(self, sem: np.ndarray) -> np.ndarray:
        """(H,W) category ids (-1 = void) -> class index, len(ids) for void/unknown."""
        k = len(self.ids)
        if k == 0:
            return np.full(sem.shape, 0, np.int64)
        pos = np.clip(np.searchsorted(self.ids, sem), 0, k - 1)
        return np.where(self.ids[pos] == sem, pos, k)

    def update(self, gt_sem: np.ndarray, pred_sem: np.ndarray) -> None:
        """gt_sem, pred_sem (H,W) int category ids, -1 = void."""
        if gt_sem.shape != pred_sem.shape:
            raise ValueError(f"label shapes differ: {gt_sem.shape} vs {pred_sem.shape}")
        k = len(self.ids)
        g = self._index(np.asarray(gt_sem).ravel())
        p = self._index(np.asarray(pred_sem).ravel())
        keep = g < k
        self.matrix += np.bincount(g[keep] * (k + 1) + p[keep], minlength=k * (k + 1)).reshape(k, k + 1)

    def iou(self) -> dict[int, float]:
        """Category id -> IoU (0..1) for the classes present in ground truth or prediction."""
        k = len(self.ids)
        tp = np.diag(self.matrix[:, :k])
        fn = self.matrix.sum(1) - tp
        fp = self.matrix[:, :k].sum(0) - tp
        denom = tp + fp + fn
        return {int(c): float(tp[i] / denom[i]) for i, c in enumerate(self.ids) if denom[i] > 0}

    def miou(self) -> float | None:
        """Mean IoU in percent over the present classes; None when there is none."""
        ious = self.iou()
        return 100.0 * float(np.mean(list(ious.values()))) if ious else None


# ---------------------------------------------------------------------------------------------
# Panoptic quality

# panopticapi's rule: a match needs IoU strictly above 0.5, which also makes matches unique.
MATCH_IOU = 0.5


class _PQCounts:
    """Per-class TP / FP / FN counts and matched-IoU sums, reduced to PQ/SQ/RQ."""

    def __init__(self, categories: dict[int, Category]):
        self.categories = dict(categories)
        self.cat_ids = np.array(sorted(self.categories), dtype=np.int64)
        k = len(self.cat_ids)
        self.tp = np.zeros(k, np.int64)
        self.fp = np.zeros(k, np.int64)
        self.fn = np.zeros(k, np.int64)
        self.iou = np.zeros(k, np.float64)

    def cat_index(self, cats: np.ndarray, where: str) -> np.ndarray:
        cats = np.asarray(cats, np.int64)
        pos = np.clip(np.searchsorted(self.cat_ids, cats), 0, max(len(self.cat_ids) - 1, 0))
        if len(cats) and (len(self.cat_ids) == 0 or np.any(self.cat_ids[pos] != cats)):
            bad = sorted(set(cats.tolist()) - set(self.cat_ids.tolist()))
            raise ValueError(f"{where} segments have category ids {bad[:5]} that are not in the label set")
        return pos

    def match(self, pair_gt, pair_pred, inter, gt_area, gt_cat, gt_crowd, pred_area, pred_cat, void_inter) -> None:
        """Match the segments of one image (or one whole sequence) and add the counts.

        Segments are numbered 0..G-1 (ground truth) and 0..P-1 (prediction).
        pair_gt, pair_pred, inter (M,): the overlapping pairs and their pixel counts.
        gt_area (G,), gt_cat (G,), gt_crowd (G,) bool; pred_area (P,), pred_cat (P,);
        void_inter (P,): pixels of each predicted segment on void ground truth.
        """
        gcat = self.cat_index(gt_cat, "ground-truth")
        pcat = self.cat_index(pred_cat, "predicted")
        gt_crowd = np.asarray(gt_crowd, bool)
        pair_gt = np.asarray(pair_gt, np.int64)
        pair_pred = np.asarray(pair_pred, np.int64)
        inter = np.asarray(inter, np.float64)
        # Void pixels do not count against a prediction: they leave its area in the union.
        union = pred_area[pair_pred] + gt_area[pair_gt] - inter - void_inter[pair_pred]
        iou = inter / np.maximum(union, 1)
        ok = (gcat[pair_gt] == pcat[pair_pred]) & ~gt_crowd[pair_gt] & (iou > MATCH_IOU)
        mg, mp, miou = pair_gt[ok], pair_pred[ok], iou[ok]
        np.add.at(self.tp, gcat[mg], 1)
        np.add.at(self.iou, gcat[mg], miou)
        g_matched = np.zeros(len(gt_area), bool)
        g_matched[mg] = True
        p_matched = np.zeros(len(pred_area), bool)
        p_matched[mp] = True
        np.add.at(self.fn, gcat[~g_matched & ~gt_crowd], 1)
        # An unmatched prediction lying mostly on void or on a crowd region of its own class is
        # ignored rather than counted false (panopticapi: > 0.5 of its area).
        crowd_pair = gt_crowd[pair_gt] & (gcat[pair_gt] == pcat[pair_pred])
        ignored = void_inter.astype(np.float64).copy()
        np.add.at(ignored, pair_pred[crowd_pair], inter[crowd_pair])
        fp = ~p_matched & (ignored / np.maximum(pred_area, 1) <= MATCH_IOU)
        np.add.at(self.fp, pcat[fp], 1)

    def result(self) -> dict:
        """{"pq","sq","rq"} in percent over the classes with any TP/FP/FN, the same for things
        ("pq_th", ...) and stuff ("pq_st", ...), "per_class", and the class counts."""
        n = self.tp + self.fp + self.fn
        denom = self.tp + 0.5 * self.fp + 0.5 * self.fn
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.where(self.tp > 0, self.iou / np.maximum(self.tp, 1), 0.0)
            rq = np.where(n > 0, self.tp / np.where(denom > 0, denom, 1), 0.0)
        pq = sq * rq
        isthing = np.array([self.categories[int(c)].isthing for c in self.cat_ids], bool)
        out: dict = {}
        for suffix, sel in (("", np.ones_like(isthing)), ("_th", isthing), ("_st", ~isthing)):
            use = sel & (n > 0)
            for name, arr in (("pq", pq), ("sq", sq), ("rq", rq)):
                out[name + suffix] = 100.0 * float(arr[use].mean()) if use.any() else None
            out["classes" + suffix] = int(use.sum())
        out["per_class"] = {
            int(c): {
                "pq": 100 * float(pq[i]),
                "sq": 100 * float(sq[i]),
                "rq": 100 * float(rq[i]),
                "tp": int(self.tp[i]),
                "fp": int(self.fp[i]),
                "fn": int(self.fn[i]),
            }
            for i, c in enumerate(self.cat_ids)
            if n[i] > 0
        }
        return out


def _pair_counts(gt_keys: np.ndarray, pred_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint pixel histogram of two (H*W,) non-negative int label maps -> (gt, pred, count)."""
    gt_keys = np.asarray(gt_keys, np.int64)
    pred_keys = np.asarray(pred_keys, np.int64)
    span = int(pred_keys.max(initial=0)) + 1
    joint, counts = np.unique(gt_keys * span + pred_keys, return_counts=True)
    return joint // span, joint % span, counts


def _segment_table(labels: PanopticLabels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sorted segment ids, their category ids and crowd flags."""
    ids = np.array(sorted(labels.segments), dtype=np.int64)
    cats = np.array([labels.segments[i].category_id for i in ids.tolist()], dtype=np.int64)
    crowd = np.array([labels.segments[i].iscrowd for i in ids.tolist()], dtype=bool)
    return ids, cats, crowd


def _dense(ids_map: np.ndarray, seg_ids: np.ndarray, where: str) -> np.ndarray:
    """(H,W) segment ids -> (H*W,) 1 + position in seg_ids, 0 for void (id 0)."""
    flat = np.asarray(ids_map, np.int64).ravel()
    if len(seg_ids) == 0:
        if np.any(flat != 0):
            raise ValueError(f"{where} labels have segment pixels but no segments")
        return np.zeros_like(flat)
    pos = np.clip(np.searchsorted(seg_ids, flat), 0, len(seg_ids) - 1)
    found = seg_ids[pos] == flat
    if np.any(~found & (flat != 0)):
        raise ValueError(f"{where} labels have pixel ids missing from their segments")
    return np.where(found, pos + 1, 0)


class PanopticAccumulator:
    """PQ/SQ/RQ the COCO way: segments matched within each frame, counts summed over frames,
    PQ averaged over the classes present (panopticapi's pq_compute)."""

    def __init__(self, categories: dict[int, Category]):
        self.counts = _PQCounts(categories)
        self.frames = 0

    def update(self, gt: PanopticLabels, pred: PanopticLabels) -> None:
        if gt.ids.shape != pred.ids.shape:
            raise ValueError(f"label shapes differ: {gt.ids.shape} vs {pred.ids.shape}")
        g_ids, g_cat, g_crowd = _segment_table(gt)
        p_ids, p_cat, _ = _segment_table(pred)
        g = _dense(gt.ids, g_ids, "ground-truth")
        p = _dense(pred.ids, p_ids, "predicted")
        pg, pp, cnt = _pair_counts(g, p)
        gt_area = np.bincount(g, minlength=len(g_ids) + 1)[1:]
        pred_area = np.bincount(p, minlength=len(p_ids) + 1)[1:]
        void_inter = np.bincount(p[g == 0], minlength=len(p_ids) + 1)[1:]
        # Segments listed but absent from the image have no pixels; panopticapi never sees them.
        g_live, p_live = gt_area > 0, pred_area > 0
        gmap = np.cumsum(g_live) - 1
        pmap = np.cumsum(p_live) - 1
        both = (pg > 0) & (pp > 0)
        self.counts.match(
            gmap[pg[both] - 1],
            pmap[pp[both] - 1],
            cnt[both],
            gt_area[g_live],
            g_cat[g_live],
            g_crowd[g_live],
            pred_area[p_live],
            p_cat[p_live],
            void_inter[p_live],
        )
        self.frames += 1

    def result(self) -> dict:
        out = self.counts.result()
        out["frames"] = self.frames
        return out


class ScenePanopticAccumulator:
    """Scene-level PQ: a segment is everything one id covers over the whole sequence, and the
    matching is done once at the end, so an object scores only if its id agrees across views.

    Key of a segment: (category, id) for things; the category alone for stuff, which has one
    segment per class by definition (its per-frame ids carry no meaning). A predicted id whose
    class flickers thus splits into one segment per class it took. Memory: one counter per
    overlapping (gt segment, predicted segment) pair, independent of the number of frames.
    """

    def __init__(self, categories: dict[int, Category]):
        self.categories = dict(categories)
        self._keys: list[dict[tuple[int, int], int]] = [{}, {}]  # gt, pred: key -> index
        self._crowd: list[bool] = []
        self._pairs: dict[tuple[int, int], int] = {}
        self._area = [np.zeros(0, np.int64), np.zeros(0, np.int64)]
        self._void = np.zeros(0, np.int64)
        self.frames = 0

    def _segment_index(self, which: int, labels: PanopticLabels) -> np.ndarray:
        """(H*W,) 1 + scene-wide segment index per pixel, 0 = void."""
        ids, cats, crowd = _segment_table(labels)
        table = self._keys[which]
        idx = np.empty(len(ids), np.int64)
        for j, (sid, cat) in enumerate(zip(ids.tolist(), cats.tolist())):
            c = self.categories.get(cat)
            key = (cat, sid if (c is None or c.isthing) else 0)
            if key not in table:
                table[key] = len(table)
                if which == 0:
                    self._crowd.append(bool(crowd[j]))
            idx[j] = table[key]
        dense = _dense(labels.ids, ids, "ground-truth" if which == 0 else "predicted")
        return np.concatenate([[0], idx + 1])[dense]

    def update(self, gt: PanopticLabels, pred: PanopticLabels) -> None:
        if gt.ids.shape != pred.ids.shape:
            raise ValueError(f"label shapes differ: {gt.ids.shape} vs {pred.ids.shape}")
        g = self._segment_index(0, gt)
        p = self._segment_index(1, pred)
        for which, lab in ((0, g), (1, p)):
            n = len(self._keys[which])
            area = np.bincount(lab, minlength=n + 1)[1:]
            grown = np.zeros(n, np.int64)
            grown[: len(self._area[which])] = self._area[which]
            self._area[which] = grown + area
        npred = len(self._keys[1])
        void = np.zeros(npred, np.int64)
        void[: len(self._void)] = self._void
        self._void = void + np.bincount(p[g == 0], minlength=npred + 1)[1:]
        pg, pp, cnt = _pair_counts(g, p)
        for a, b, c in zip(pg.tolist(), pp.tolist(), cnt.tolist()):
            if a and b:
                self._pairs[(a - 1, b - 1)] = self._pairs.get((a - 1, b - 1), 0) + c
        self.frames += 1

    def result(self) -> dict:
        counts = _PQCounts(self.categories)
        gkeys = sorted(self._keys[0].items(), key=lambda kv: kv[1])
        pkeys = sorted(self._keys[1].items(), key=lambda kv: kv[1])
        pairs = np.array(list(self._pairs.keys()), np.int64).reshape(-1, 2)
        counts.match(
            pairs[:, 0],
            pairs[:, 1],
            np.array(list(self._pairs.values()), np.int64),
            self._area[0],
            np.array([k[0] for k, _ in gkeys], np.int64),
            np.array(self._crowd, bool),
            self._area[1],
            np.array([k[0] for k, _ in pkeys], np.int64),
            self._void,
        )
        out = counts.result()
        out["frames"] = self.frames
        return out


# ---------------------------------------------------------------------------------------------
# Cross-view id consistency


def covisible_correspondences(
    depth_a: np.ndarray,
    pose_a: np.ndarray,
    depth_b: np.ndarray,
    pose_b: np.ndarray,
    K: np.ndarray,
    rel_tol: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of view a that view b also sees, and where.

    depth (H,W) metres (0 = invalid), pose camera-to-world (4,4), K (3,3) shared. A pixel of a
    is co-visible when its back-projected point lands inside b in front of the camera and b's
    depth at the nearest pixel agrees within `rel_tol` (relative), i.e. it is not occluded.
    Returns flat pixel indices (M,) into a and (M,) into b.
    """
    H, W = depth_a.shape
    K = np.asarray(K, np.float64)
    rows, cols = np.nonzero(depth_a > 0)
    z = depth_a[rows, cols].astype(np.float64)
    x = (cols - K[0, 2]) * (z / K[0, 0])
    y = (rows - K[1, 2]) * (z / K[1, 1])
    rel = np.linalg.inv(np.asarray(pose_b, np.float64)) @ np.asarray(pose_a, np.float64)  # a -> b
    # Component-wise rather than an (N,3) @ (3,3) matmul: BLAS threads cost more than they
    # save on such thin products.
    qx, qy, qz = (rel[i, 0] * x + rel[i, 1] * y + rel[i, 2] * z + rel[i, 3] for i in range(3))
    front = qz > 1e-6
    zq = np.where(front, qz, 1.0)
    u = np.rint(K[0, 0] * qx / zq + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * qy / zq + K[1, 2]).astype(np.int64)
    inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, zq = u[inside], v[inside], zq[inside]
    zb = depth_b[v, u].astype(np.float64)
    agree = (zb > 0) & (np.abs(zb - zq) <= rel_tol * zb)
    src = (rows[inside] * W + cols[inside])[agree]
    return src, (v * W + u)[agree]


def id_agreement(ids_a: np.ndarray, ids_b: np.ndarray) -> tuple[int, int]:
    """(agreeing, total) over corresponding labelled pixels after the best one-to-one id matching.

    ids_a, ids_b (M,) segment ids of the same physical points in two views; pixels void (0) in
    either view are left out. The matching maximises the number of agreeing pixels (Hungarian).
    """
    keep = (ids_a != 0) & (ids_b != 0)
    a, b = ids_a[keep], ids_b[keep]
    if len(a) == 0:
        return 0, 0
    pa, pb, counts = _pair_counts(a, b)
    ua, ia = np.unique(pa, return_inverse=True)
    ub, ib = np.unique(pb, return_inverse=True)
    table = np.zeros((len(ua), len(ub)), np.int64)
    table[ia, ib] = counts
    r, c = linear_sum_assignment(table, maximize=True)
    return int(table[r, c].sum()), int(len(a))


class IdConsistencyAccumulator:
    """Cross-view id consistency: for frame pairs `gap` apart, the share of co-visible labelled
    pixels whose ids agree after the best one-to-one matching of the two frames' ids.

    Frames are keyed by their index, so a frame missing from a sequence only drops its own pairs;
    the frames of the last `gap` indices are kept. `share` is pixel-weighted over all pairs and
    counts the pixels labelled in both views; `share_any` also counts those labelled in one view
    only (void in the other) as disagreeing, so an object that drops out of a view lowers it;
    `mean_pair` averages the per-pair shares.
    """

    def __init__(self, K: np.ndarray, gap: int = 10, rel_tol: float = 0.05):
        if gap < 1:
            raise ValueError(f"id consistency gap must be >= 1, got {gap}")
        self.K = np.asarray(K, np.float64)
        self.gap = int(gap)
        self.rel_tol = rel_tol
        self._recent: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._next = 0
        self.agree = 0
        self.total = 0
        self.one_sided = 0
        self._pair_shares: list[float] = []

    def update(self, ids: np.ndarray, depth: np.ndarray, pose: np.ndarray, index: int | None = None) -> None:
        """ids (H,W) segment ids (0 = void), depth (H,W) metres, pose (4,4) camera-to-world;
        index: the frame's position in the sequence (default: one after the previous)."""
        index = self._next if index is None else int(index)
        self._next = index + 1
        earlier = self._recent.get(index - self.gap)
        if earlier is not None:
            ids_a, depth_a, pose_a = earlier
            src, dst = covisible_correspondences(depth_a, pose_a, depth, pose, self.K, self.rel_tol)
            la, lb = ids_a.ravel()[src], np.asarray(ids).ravel()[dst]
            agree, total = id_agreement(la, lb)
            self.one_sided += int(np.count_nonzero((la != 0) != (lb != 0)))
            if total:
                self.agree += agree
                self.total += total
                self._pair_shares.append(agree / total)
        self._recent[index] = (np.asarray(ids), np.asarray(depth), np.asarray(pose))
        for old in [i for i in self._recent if i <= index - self.gap]:
            del self._recent[old]

    def result(self) -> dict:
        return {
            "share": self.agree / self.total if self.total else None,
            "share_any": self.agree / (self.total + self.one_sided) if self.total + self.one_sided else None,
            "mean_pair": float(np.mean(self._pair_shares)) if self._pair_shares else None,
            "pairs": len(self._pair_shares),
            "gap": self.gap,
        }
