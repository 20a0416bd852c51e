"""The lifting stage: STL-refined pseudo-labels train the map's semantic layer and the head.

After each mapping step the pipeline hands `lift` the keyframe window just optimised (current
frame first, then the keyframes that overlap it most). Its first `stl.frames` views (T) with
pseudo-labels are refined by STL (`panotaichi.stl`), then the Gaussians' semantic parameters
(embedding, semantic radius, semantic opacity) and the panoptic head are optimised for a few
iterations on those T frames: each iteration renders the semantic layer of `views_per_step` of
them (taken in turn; 0: all T, Eq. 13's mean) and applies the matched CE + dice + focal losses
of Eq. 13 at `sample_pixels` of each view's labelled pixels (0: all) (the colour and depth terms
are the mapping stage's). The first `warmup_frames` frames get `warmup_iterations` each.

With STL's persistent tracks (`panoptic.anchor_tracks`), a track matched in `anchor_after`
frames is bound to the region it was matched to: from then on that region is its region in every
view, and the Hungarian matching assigns only the free regions. Re-matched per view, a region
that a new object took carried its class along with it, and the rooms behind the camera were
rendered as whatever their regions were matched to last (docs/PANOPTIC.md).

At the end of a run, `refine` trains once more on every keyframe (`panoptic.final_passes` times,
labelled from STL's memory): what the camera left long ago is otherwise revisited only by the
few replayed views per call, and the final map forgot a class seen in one stretch of the
sequence in some runs (docs/PANOPTIC.md).

`render_panoptic(pose)` renders the semantic layer, runs the head and MaskFormer's panoptic
post-processing; thing ids are region indices + 1, stable across views.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
import torch

from panotaichi.config import Config
from panotaichi.kernels.config import TILE
from panotaichi.map.gaussians import GaussianMap
from panotaichi.panoptic.head import PanopticHead
from panotaichi.panoptic.inference import panoptic_inference
from panotaichi.panoptic.matching import Anchors, LossWeights, MatchedLoss, matched_loss
from panotaichi.panoptic.sampling import mixed_pick, mixed_tile_weights, tile_weights
from panotaichi.slam.pose import world_to_camera
from panotaichi.map.render import render_snapshot
from panotaichi.stl import SpatialTemporalLifting
from panotaichi.types import Category, Frame, Intrinsics, PanopticLabels, Segment


class LiftStats(NamedTuple):
    loss: float  # mean weighted loss over the call's iterations
    iterations: int
    seconds: float
    stl_seconds: float  # wall time of STL (0 without it)
    frames: int  # frames with labels the call trained on
    segments: int  # target segments over those frames
    ce: float
    dice: float
    focal: float


class _Target(NamedTuple):
    pose: np.ndarray  # c2w (4,4)
    pixels: torch.Tensor  # (L,) flat indices of labelled pixels
    segment: torch.Tensor  # (L,) target index of each, in [0, G)
    classes: torch.Tensor  # (G,) class index
    tile: torch.Tensor  # (L,) flat index of each pixel's render tile
    occupied: torch.Tensor  # (M,) the tiles holding labelled pixels
    tile_weight: torch.Tensor  # (M,) their segment-balanced weights (sampling.tile_weights)
    weight: torch.Tensor | None  # (L,) soft target value of each pixel's segment (None: 1)
    tracks: np.ndarray  # (G,) segment id of each target (an STL track + 1 with persistent STL)
    frame: int  # index of the frame the labels are of


class PanopticLifter:
    def __init__(self, cfg: Config, intrinsics: Intrinsics, categories: dict[int, Category], gmap: GaussianMap):
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.categories = categories
        self.gmap = gmap
        self.device = gmap.device
        pc = cfg.panoptic
        self.class_ids = sorted(categories)
        self._class_index = {c: i for i, c in enumerate(self.class_ids)}
        self.isthing = [categories[c].isthing for c in self.class_ids]
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(pc.seed)
            self.head = PanopticHead(len(self.class_ids), pc.num_regions, pc.hidden).to(self.device)
        self.head_opt = torch.optim.Adam(self.head.parameters(), lr=pc.lr_head)
        self.weights = LossWeights(pc.weight_ce, pc.weight_dice, pc.weight_focal, pc.no_object_weight)
        self.stl = SpatialTemporalLifting(cfg.stl, categories, self.device) if cfg.stl.enabled else None
        self.seen: set[int] = set()  # indices of frames lifted so far
        self.gen = torch.Generator().manual_seed(pc.seed)
        self._leaves: tuple | None = None  # the map's semantic leaves the optimiser below steps
        self._opt: torch.optim.Adam | None = None
        self.anchoring = pc.anchor_tracks and cfg.stl.enabled and cfg.stl.persistent  # track ids stable
        self.anchors: dict[int, int] = {}  # track (segment id) -> its region
        self.sightings: dict[int, set[int]] = {}  # unbound track -> frames it was matched in

    # -- training -------------------------------------------------------------------------------
    def _target(
        self, frame: int, labels: PanopticLabels, pose: np.ndarray, confidence: np.ndarray | None = None
    ) -> _Target | None:
        """The training target of one view of frame index `frame`; `confidence` (H,W) the STL vote
        share of each pixel's label, used as its soft target value with `stl.soft`."""
        flat = labels.ids.reshape(-1).astype(np.int64)
        order, classes = [], []
        for sid, seg in sorted(labels.segments.items()):
            if seg.category_id in self._class_index:
                order.append(sid)
                classes.append(self._class_index[seg.category_id])
        if not order:
            return None
        order_a = np.array(order, dtype=np.int64)
        pos = np.clip(np.searchsorted(order_a, flat), 0, len(order_a) - 1)
        seg = np.where(order_a[pos] == flat, pos, -1)
        area = np.bincount(seg[seg >= 0], minlength=len(order_a))
        small = area < self.cfg.panoptic.min_target_pixels
        seg[(seg >= 0) & small[np.maximum(seg, 0)]] = -1
        kept = np.nonzero(~small)[0]
        if len(kept) == 0:
            return None
        remap = np.full(len(order_a), -1, dtype=np.int64)
        remap[kept] = np.arange(len(kept))
        pixels = np.nonzero(seg >= 0)[0]
        w = labels.ids.shape[1]
        tile = (pixels // w) // TILE * -(-w // TILE) + (pixels % w) // TILE
        dev = self.device
        segment = torch.from_numpy(remap[seg[pixels]]).to(dev)
        tile_t, occupied = torch.from_numpy(tile).to(dev), torch.from_numpy(np.unique(tile)).to(dev)
        return _Target(
            np.asarray(pose, np.float64),
            torch.from_numpy(pixels).to(dev),
            segment,
            torch.tensor(np.array(classes)[kept], dtype=torch.long, device=dev),
            tile_t,
            occupied,
            tile_weights(tile_t, segment, occupied, len(kept)),
            None if confidence is None else torch.from_numpy(confidence.reshape(-1)[pixels].astype(np.float32)).to(dev),
            order_a[kept],
            int(frame),
        )

    def _semantic_optimizer(self) -> torch.optim.Adam:
        """Adam over the map's semantic leaves, rebuilt whenever the map re-made them (growth, pruning)."""
        params = self.gmap.semantic_params()
        leaves = (params["sem"], params["sem_log_radius"], params["sem_opacity_logit"])
        if self._leaves is None or any(a is not b for a, b in zip(leaves, self._leaves)):
            pc = self.cfg.panoptic
            self._leaves = leaves
            self._opt = torch.optim.Adam(
                [
                    {"params": [leaves[0]], "lr": pc.lr_semantic},
                    {"params": [leaves[1]], "lr": pc.lr_sem_radius},
                    {"params": [leaves[2]], "lr": pc.lr_sem_opacity},
                ],
                fused=True,  # one kernel over the three leaves: 12.3 -> 3.5 ms a step at 200k Gaussians
            )
        return self._opt

    def _render_semantic(self, pose: np.ndarray, tiles: torch.Tensor | None = None):
        """Semantic layer at c2w `pose` (only `tiles`, see `render`), differentiable in the semantic
        parameters only; caller holds the lock."""
        snap = self.gmap.activated()
        snap = snap._replace(
            means=snap.means.detach(),
            colors=snap.colors.detach(),
            radius=snap.radius.detach(),
            opacity=snap.opacity.detach(),
        )
        return render_snapshot(snap, world_to_camera(snap.means, pose), self.intrinsics, layers="semantic", tiles=tiles)

    def _sample(self, tgt: _Target) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(indices into tgt.pixels of the pixels a step scores, the tile mask to render or None).

        With sample_tiles < 1 the pixels are drawn from a share of the labelled tiles and only
        those tiles are rendered: the render is most of a step's cost. `balance` of the tiles
        and pixels are drawn with small target segments drawn up (sampling.py)."""
        pc = self.cfg.panoptic
        if pc.sample_pixels == 0:  # every labelled pixel, the whole view
            return torch.arange(len(tgt.pixels), device=self.device), None
        if pc.sample_tiles >= 1.0:
            return self._pick(tgt.segment, pc.sample_pixels), None
        m = len(tgt.occupied)
        k = max(1, math.ceil(pc.sample_tiles * m))
        if pc.balance > 0:
            weight = mixed_tile_weights(tgt.tile_weight, pc.balance)
            drawn = torch.multinomial(weight.cpu(), k, replacement=False, generator=self.gen)
        else:
            drawn = torch.randperm(m, generator=self.gen)[:k]
        chosen = tgt.occupied[drawn.to(self.device)]
        w, h = self.intrinsics.width, self.intrinsics.height
        mask = torch.zeros(-(-h // TILE), -(-w // TILE), dtype=torch.bool, device=self.device)
        mask.view(-1)[chosen] = True
        cand = mask.view(-1)[tgt.tile].nonzero()[:, 0]
        return cand[self._pick(tgt.segment[cand], pc.sample_pixels)], mask

    def _pick(self, segment: torch.Tensor, n: int) -> torch.Tensor:
        """Indices into segment (C,) of the at most n candidate pixels a step scores."""
        if self.cfg.panoptic.balance > 0:
            return mixed_pick(segment, n, self.cfg.panoptic.balance, self.gen)
        return torch.randperm(len(segment), generator=self.gen)[:n].to(self.device)

    def _recalled(self, frame: Frame, pose: np.ndarray) -> _Target | None:
        """The target of a replayed keyframe: STL's memory of it, or its pseudo-labels without one."""
        if frame.pseudo_labels is None:
            return None
        if self.stl is not None and self.cfg.stl.persistent:
            return self._target(frame.index, self.stl.recall(frame, pose), pose)
        return self._target(frame.index, frame.pseudo_labels, pose)

    def _anchors(self, tgt: _Target) -> Anchors | None:
        """The bound regions of the view's targets, and the bound regions it does not show."""
        if not self.anchoring:
            return None
        pairs = [(self.anchors[int(t)], g) for g, t in enumerate(tgt.tracks) if int(t) in self.anchors]
        regions = np.array([r for r, _ in pairs], dtype=np.int64)
        absent = np.setdiff1d(np.fromiter(self.anchors.values(), np.int64, len(self.anchors)), regions)
        return Anchors(regions, np.array([g for _, g in pairs], dtype=np.int64), absent)

    def _bind(self, tgt: _Target, loss: MatchedLoss) -> None:
        """Count the frames each unbound track was matched in; bind it once they reach anchor_after,
        while an eighth of the regions stays free for the tracks still to come to be matched to."""
        free_kept = max(1, self.head.num_regions // 8)
        for region, g in zip(loss.regions.tolist(), loss.targets.tolist()):
            track = int(tgt.tracks[g])
            if track in self.anchors or len(self.anchors) >= self.head.num_regions - free_kept:
                continue
            frames = self.sightings.setdefault(track, set())
            frames.add(tgt.frame)
            if len(frames) >= self.cfg.panoptic.anchor_after:
                self.anchors[track] = region
                del self.sightings[track]

    def _view_loss(self, tgt: _Target) -> MatchedLoss:
        """The matched losses of one view at the pixels `_sample` draws; caller holds the lock."""
        pick, tiles = self._sample(tgt)
        pixels, segment = tgt.pixels[pick], tgt.segment[pick]
        out = self._render_semantic(tgt.pose, tiles)
        sem = out.semantic.reshape(-1, 3)[pixels]  # (P,3)
        mask_logits, class_logits = self.head(sem)
        masks = torch.zeros(len(pixels), len(tgt.classes), device=self.device)
        value = 1.0 if tgt.weight is None or not self.cfg.stl.soft else tgt.weight[pick]
        masks[torch.arange(len(pixels), device=self.device), segment] = value
        loss = matched_loss(mask_logits, class_logits, masks, tgt.classes, self.weights, self._anchors(tgt))
        if self.anchoring:
            self._bind(tgt, loss)
        return loss

    def _step(self, targets: list[_Target]) -> tuple[torch.Tensor, ...] | None:
        """One optimiser step on the mean loss of `targets`' views (Eq. 13's 1/T sum); returns
        the (total, ce, dice, focal) means, or None on an empty map."""
        with self.gmap.lock:
            if self.gmap.n == 0:
                return None
            opt = self._semantic_optimizer()
            losses = [self._view_loss(t) for t in targets]
            terms = tuple(sum(getattr(x, k) for x in losses) / len(losses) for k in ("total", "ce", "dice", "focal"))
            opt.zero_grad(set_to_none=True)
            self.head_opt.zero_grad(set_to_none=True)
            terms[0].backward()
            opt.step()
            self.head_opt.step()
        return terms

    def lift(self, window: list[tuple[Frame, np.ndarray]], replay: list | None = None) -> LiftStats:
        """Run STL on the window's first T labelled views, then optimise semantics + head on them
        and on the `replay` views [(Frame, c2w)] (keyframes from elsewhere in the scene, labelled
        from STL's memory, so that the head does not forget what it learnt there)."""
        start = time.perf_counter()
        pc = self.cfg.panoptic
        views = [(f, p) for f, p in window if f.pseudo_labels is not None][: self.cfg.stl.frames]
        if not views:
            return LiftStats(0.0, 0, time.perf_counter() - start, 0.0, 0, 0, 0.0, 0.0, 0.0)
        views.sort(key=lambda v: v[0].index)  # STL associates oldest first
        stl_s = 0.0
        if self.stl is not None:
            res = self.stl(views)
            stl_s = res.seconds
            labels, confidence = res.labels, res.confidence
        else:
            labels, confidence = [f.pseudo_labels for f, _ in views], [None] * len(views)
        targets = [
            t
            for t in (self._target(f.index, lab, p, c) for lab, (f, p), c in zip(labels, views, confidence))
            if t is not None
        ]
        targets += [t for t in (self._recalled(f, p) for f, p in replay or ()) if t is not None]
        warm = len(self.seen) < pc.warmup_frames
        self.seen.update(f.index for f, _ in views)
        if not targets:
            return LiftStats(0.0, 0, time.perf_counter() - start, stl_s, 0, 0, 0.0, 0.0, 0.0)
        mean, done = self._train(targets, pc.warmup_iterations if warm else pc.iterations)
        return LiftStats(
            float(mean[0]),
            done,
            time.perf_counter() - start,
            stl_s,
            len(targets),
            sum(len(t.classes) for t in targets),
            float(mean[1]),
            float(mean[2]),
            float(mean[3]),
        )

    def _train(self, targets: list[_Target], iterations: int) -> tuple[np.ndarray, int]:
        """`iterations` steps over `targets`, `views_per_step` views a step taken in turn from a
        shuffled order; returns the mean (total, ce, dice, focal) and the steps done."""
        sums, done = np.zeros(4), 0
        order = torch.randperm(len(targets), generator=self.gen).tolist()
        per_step = self._views_per_step(len(targets))
        for it in range(iterations):
            picked = [targets[order[(it * per_step + v) % len(order)]] for v in range(min(per_step, len(targets)))]
            terms = self._step(picked)
            if terms is None:
                break
            sums += [t.item() for t in terms]
            done += 1
        return sums / max(done, 1), done

    def _views_per_step(self, n_targets: int) -> int:
        return self.cfg.panoptic.views_per_step or n_targets

    def refine(self, keyframes: list[tuple[Frame, np.ndarray]]) -> int:
        """At the end of a run: train on every keyframe [(Frame, c2w)] `panoptic.final_passes`
        times, each labelled from STL's memory (as a replayed view), so that the final map still
        knows what the camera left long ago (replay alone revisits each keyframe a few times).
        Returns the steps done."""
        passes = self.cfg.panoptic.final_passes
        targets = [t for t in (self._recalled(f, p) for f, p in keyframes) if t is not None] if passes else []
        if not targets:
            return 0
        return self._train(targets, -(-passes * len(targets) // self._views_per_step(len(targets))))[1]

    # -- inference ------------------------------------------------------------------------------
    def render_panoptic(self, pose: np.ndarray) -> tuple[np.ndarray, dict[int, Segment]]:
        """Panoptic labels of the map at c2w `pose`: ids (H,W) int32 (0 = void), {id: Segment}."""
        pc = self.cfg.panoptic
        h, w = self.intrinsics.height, self.intrinsics.width
        with torch.no_grad(), self.gmap.lock:  # the lock also keeps `lift` from stepping the head meanwhile
            if self.gmap.n == 0:
                return np.zeros((h, w), np.int32), {}
            out = self._render_semantic(pose)
            mask_logits, class_logits = self.head(out.semantic.reshape(-1, 3))
            valid = out.semantic_alpha.reshape(-1) > pc.silhouette_threshold
            ids, segments = panoptic_inference(
                mask_logits,
                class_logits,
                self.class_ids,
                self.isthing,
                pc.confidence_threshold,
                pc.overlap_threshold,
                valid,
                round(pc.min_area * h * w),
                pc.stuff_radius,
                (h, w),
            )
        return ids.reshape(h, w), segments

    # -- checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "head": self.head.state_dict(),
            "head_opt": self.head_opt.state_dict(),
            "seen": sorted(self.seen),
            "gen": self.gen.get_state(),
            "stl": self.stl.state_dict() if self.stl is not None else None,
            "anchors": dict(self.anchors),
            "sightings": {t: sorted(f) for t, f in self.sightings.items()},
        }

    def load_state_dict(self, d: dict) -> None:
        self.head.load_state_dict(d["head"])
        self.head_opt.load_state_dict(d["head_opt"])
        self.seen = set(int(i) for i in d["seen"])
        self.gen.set_state(d["gen"])
        if self.stl is not None and d.get("stl") is not None:
            self.stl.load_state_dict(d["stl"])
        self.anchors = {int(t): int(r) for t, r in d.get("anchors", {}).items()}
        self.sightings = {int(t): set(int(i) for i in f) for t, f in d.get("sightings", {}).items()}
        self._leaves = self._opt = None
