"""The 2D label-noise model: turns a ground-truth panoptic frame into the pseudo-labels a 2D
panoptic model would give, in pure numpy (+ OpenCV morphology), seeded per frame.

Errors, each drawn anew every frame (so they flicker as a per-frame model's do): missed things
(small ones most often) -> void; under-segmentation (touching things merged); over-segmentation
(a thing split along a random line); class confusion between plausible classes; erosion /
dilation of things; a smooth wobble of all boundaries and, sometimes, a void band along them;
spurious (hallucinated) segments; dropping of tiny fragments; per-frame random segment ids and
scores. Stuff keeps one segment per class. All rates are those of `SynthConfig` times `level`;
at level 0 the output is the ground truth up to a renaming of the ids.
"""

from __future__ import annotations

import cv2
import numpy as np

from panotaichi.config import SynthConfig
from panotaichi.synth.categories import CATEGORY_BY_NAME, CONFUSABLE
from panotaichi.types import Category, Segment

CONFUSABLE_IDS: dict[int, tuple[int, ...]] = {
    CATEGORY_BY_NAME[a].id: tuple(CATEGORY_BY_NAME[b].id for b in bs) for a, bs in CONFUSABLE.items()
}
MAX_ID = (1 << 24) - 1  # COCO panoptic PNGs hold 24-bit ids


def _random_ids(rng: np.random.Generator, n: int) -> np.ndarray:
    """n distinct ids in [1, MAX_ID]."""
    out = np.zeros(0, np.int64)
    while len(out) < n:
        draw = np.concatenate([out, rng.integers(1, MAX_ID + 1, size=2 * n)])
        _, first = np.unique(draw, return_index=True)
        out = draw[np.sort(first)]
    return out[:n]


class _Frame:
    """Working state: lab (H,W) int64 dense labels 1..n (0 = void), cat (n+1,) category per label,
    doubtful: labels a model would be less sure of (confused or hallucinated), scored lower."""

    def __init__(self, lab: np.ndarray, cat: np.ndarray, isthing: dict[int, bool]):
        self.lab, self.cat, self.isthing = lab, cat, isthing
        self.doubtful: set[int] = set()

    def add(self, category: int) -> int:
        self.cat = np.append(self.cat, category)
        return len(self.cat) - 1

    def remap(self, table: np.ndarray) -> None:
        self.lab = table[self.lab]

    def areas(self) -> np.ndarray:
        return np.bincount(self.lab.ravel(), minlength=len(self.cat))

    def things(self) -> np.ndarray:
        """Labels of thing classes present in the image."""
        live = np.nonzero(self.areas()[1:])[0] + 1
        return np.array([k for k in live if self.isthing.get(int(self.cat[k]), False)], np.int64)


def _merge_touching(f: _Frame, rng: np.random.Generator, p: float) -> None:
    """Under-segmentation: each pair of touching things merges with probability p (into the larger)."""
    if p <= 0:
        return
    thing = np.zeros(len(f.cat), bool)
    thing[f.things()] = True
    pairs = []
    for a, b in ((f.lab[:, :-1], f.lab[:, 1:]), (f.lab[:-1], f.lab[1:])):
        m = (a != b) & thing[a] & thing[b]
        lo, hi = np.minimum(a[m], b[m]), np.maximum(a[m], b[m])
        pairs.append(lo * len(f.cat) + hi)
    pairs = np.unique(np.concatenate(pairs))
    if not len(pairs):
        return
    pairs = pairs[rng.uniform(size=len(pairs)) < p]
    area = f.areas()
    parent = np.arange(len(f.cat))

    def root(k: int) -> int:
        while parent[k] != k:
            k = parent[k]
        return k

    for key in pairs.tolist():
        a, b = root(key // len(f.cat)), root(key % len(f.cat))
        if a != b:
            big, small = (a, b) if area[a] >= area[b] else (b, a)
            parent[small] = big
            area[big] += area[small]
    f.remap(np.array([root(k) for k in range(len(f.cat))]))


def _split(f: _Frame, rng: np.random.Generator, p: float, min_area: int) -> None:
    """Over-segmentation: a thing splits in two along a random line near its centroid."""
    area = f.areas()
    for k in f.things():
        if area[k] < min_area or rng.uniform() >= p:
            continue
        rows, cols = np.nonzero(f.lab == k)
        angle = rng.uniform(0, np.pi)
        s = (cols - cols.mean()) * np.cos(angle) + (rows - rows.mean()) * np.sin(angle)
        side = s > rng.normal(0, 0.3) * s.std()
        if side.all() or not side.any():
            continue
        new = f.add(int(f.cat[k]))
        f.lab[rows[side], cols[side]] = new


def _confuse(f: _Frame, rng: np.random.Generator, p_thing: float, p_stuff: float) -> None:
    for k in np.nonzero(f.areas()[1:])[0] + 1:
        c = int(f.cat[k])
        options = CONFUSABLE_IDS.get(c, ())
        if options and rng.uniform() < (p_thing if f.isthing.get(c, False) else p_stuff):
            f.cat[k] = options[int(rng.integers(len(options)))]
            f.doubtful.add(int(k))


def _morph(f: _Frame, rng: np.random.Generator, p: float, max_px: float) -> None:
    """Erode (freed pixels -> void) or dilate (over the neighbours) some things."""
    if max_px < 1:
        return
    for k in f.things():
        if rng.uniform() >= p:
            continue
        r = int(rng.integers(1, int(max_px) + 1))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        mask = (f.lab == k).astype(np.uint8)
        if rng.uniform() < 0.5:
            f.lab[(mask > 0) & (cv2.erode(mask, kernel) == 0)] = 0
        else:
            f.lab[cv2.dilate(mask, kernel) > 0] = k


def _spurious(f: _Frame, rng: np.random.Generator, mean: float, things: list[int]) -> None:
    """Hallucinated segments: ellipses of a random thing class painted over the frame."""
    H, W = f.lab.shape
    for _ in range(int(rng.poisson(mean)) if mean > 0 else 0):
        mask = np.zeros((H, W), np.uint8)
        center = (int(rng.integers(W)), int(rng.integers(H)))
        axes = (int(rng.uniform(0.03, 0.12) * W) + 1, int(rng.uniform(0.03, 0.12) * H) + 1)
        cv2.ellipse(mask, center, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        k = f.add(things[int(rng.integers(len(things)))])
        f.lab[mask > 0] = k
        f.doubtful.add(k)


def _warp(f: _Frame, rng: np.random.Generator, amp_px: float) -> None:
    """Wobble every boundary: sample the labels through a smooth random displacement field."""
    if amp_px <= 0:
        return
    H, W = f.lab.shape
    field = rng.normal(0, amp_px, size=(2, 6, 8)).astype(np.float32)
    dx = cv2.resize(field[0], (W, H), interpolation=cv2.INTER_CUBIC)
    dy = cv2.resize(field[1], (W, H), interpolation=cv2.INTER_CUBIC)
    rows, cols = np.mgrid[0:H, 0:W]
    src_r = np.clip(np.rint(rows + dy), 0, H - 1).astype(np.int64)
    src_c = np.clip(np.rint(cols + dx), 0, W - 1).astype(np.int64)
    f.lab = f.lab[src_r, src_c]


def _boundary_void(f: _Frame) -> None:
    lab = f.lab
    edge = np.zeros(lab.shape, bool)
    edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    edge[1:] |= lab[1:] != lab[:-1]
    lab[edge] = 0


def _one_stuff_segment(f: _Frame) -> None:
    """Stuff labels of the same class become one segment, as panoptic inference outputs them."""
    table = np.arange(len(f.cat))
    first: dict[int, int] = {}
    for k in range(1, len(f.cat)):
        c = int(f.cat[k])
        if not f.isthing.get(c, False):
            table[k] = first.setdefault(c, k)
    f.remap(table)


def pseudo_labels(
    ids: np.ndarray,
    segments: dict[int, Segment],
    categories: dict[int, Category],
    rng: np.random.Generator,
    level: float,
    cfg: SynthConfig = SynthConfig(),
) -> tuple[np.ndarray, dict[int, Segment]]:
    """ids (H,W) int ground-truth segment ids (0 = void), segments id -> Segment ->
    ((H,W) int32 pseudo-label ids, id -> Segment with a score)."""
    H, W = ids.shape
    present = np.unique(ids[ids != 0])
    lab = np.searchsorted(present, ids) + 1
    lab[ids == 0] = 0
    isthing = {c.id: c.isthing for c in categories.values()}
    f = _Frame(lab.astype(np.int64), np.array([0] + [segments[int(i)].category_id for i in present], np.int64), isthing)
    px = level * W / 320.0  # pixel amplitudes are given at 320 wide
    p = lambda rate: min(1.0, rate * level)  # noqa: E731

    # misses: small things most often
    area = f.areas()
    keep = np.arange(len(f.cat))
    for k in f.things():
        miss = p(cfg.miss_small) if area[k] < cfg.small_area * H * W else p(cfg.miss_any)
        if rng.uniform() < miss:
            keep[k] = 0
    f.remap(keep)
    _merge_touching(f, rng, p(cfg.merge))
    _split(f, rng, p(cfg.split), int(0.005 * H * W))
    _confuse(f, rng, p(cfg.confuse_thing), p(cfg.confuse_stuff))
    _morph(f, rng, p(cfg.morph), cfg.morph_px * px)
    _spurious(f, rng, cfg.spurious * level, [c.id for c in categories.values() if c.isthing])
    _warp(f, rng, cfg.warp_px * px)
    if rng.uniform() < p(cfg.boundary_void):
        _boundary_void(f)
    _one_stuff_segment(f)
    area = f.areas()
    small = area < cfg.min_area * H * W * level
    small[0] = False
    table = np.where(small, 0, np.arange(len(f.cat)))
    f.remap(table)

    live = np.nonzero(f.areas()[1:])[0] + 1
    new_ids = _random_ids(rng, len(live))
    lut = np.zeros(len(f.cat), np.int64)
    lut[live] = new_ids
    doubtful = np.array([int(k) in f.doubtful for k in live], bool)
    scores = np.where(doubtful, rng.uniform(0.3, 0.8, size=len(live)), rng.uniform(0.6, 1.0, size=len(live)))
    out = {int(i): Segment(int(i), int(f.cat[k]), score=round(float(s), 4)) for i, k, s in zip(new_ids, live, scores)}
    return lut[f.lab].astype(np.int32), out
