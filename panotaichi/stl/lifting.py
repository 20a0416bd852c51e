"""Spatial-Temporal Lifting (PanoSLAM Sec. 3.2, Eq. 11-12): pseudo-labels made to agree in 3D.

The T frames of the mapping window are back-projected with their depth, pose and intrinsics
(Eq. 11) and quantised to voxels of size S_n in a Taichi hash table (`hashing.py`); pixels that
share a voxel are in correspondence and get the same label, the voxel's mean of the one-hot
region predictions arg-maxed, i.e. its majority label (Eq. 12). Classes follow the regions.

What the paper leaves open is how segment ids of different frames become comparable: a 2D model
numbers its segments per frame. Here they are associated with *tracks*, frame by frame, oldest
first, through a voxel label memory:

1. Every voxel remembers a track: the winner of the last vote there, or the first track that
   reached it.
2. For each segment of frame t (largest first), count how many of its pixels fall in voxels that
   already carry a track, per track, counting only tracks of its kind (thing / stuff;
   `claim_same_kind`) and, for a stuff segment, of its class (`stuff_class_match`). If at least
   `min_overlap` of those pixels (and at least `min_pixels`) point at one track, the segment
   joins that track; otherwise it opens a new track. Several segments of one frame may join one
   track: a 2D model that splits an object in one view is merged by the views that do not.
   Counted over every track, a lamp on a wall that the first views called wall found the wall's
   track in most of its voxels and opened a new track in every view; a rug that the first view
   called floor was the floor's for good (docs/PANOPTIC.md).
3. Voxels the frame reaches first take its tracks.

A view that merges two things into one segment opens one track for both, and with the memory
every later view's segments of either thing join it. With `split_merged` a thing track that
several segments of one frame join, in more of its frames than it was one segment, splits: the
smaller segments take new tracks, and their voxels' memory and earlier votes go with them.

With `stuff_by_class` a stuff segment joins its class's one track whatever its voxels say. It
is off by default: a view that gives a whole stuff segment the wrong class then votes for the
wrong track everywhere, and the map came out worse with it (docs/PANOPTIC.md).

Then every voxel votes and each pixel takes its voxel's winner; void pixels with depth take it
too, so labels seen in one view fill holes of another. With `keep_segments` (off by default) a
labelled pixel takes it only where its segment is outvoted (its track has fewer votes than the
winner) in more than half of the segment's pixels: a segment that other views contradict, a
hallucinated or misclassified one, is relabelled; one that only its boundary voxels contradict
keeps its shape. A 5 cm voxel that holds the edges of two objects gets a vote for each from every
view that sees both, and the tie goes to one of them for all its pixels: per pixel, STL's labels
scored below the pseudo-labels they came from, but the map trained on the kept segments lost its
floor on a small scene (docs/PANOPTIC.md). A view casts one vote per track it shows
in a voxel, not one per pixel: a close view puts many pixels into a voxel that a far view hits
with a few, and would otherwise outvote every other view there (ties go to the track with more
pixels). All in Taichi (`VoteTable`): a hash table of (voxel, track, view) triples dedupes the
votes, one of (voxel, track) pairs counts them, an atomic max over the packed
votes | pixels | track picks each voxel's winner; the winner's share of the votes is the
pixel's confidence, its target value with `soft` (Eq. 12's mean, kept at its largest entry). A
track's class is the pixel-weighted majority of its segments' classes, so class flicker between
views is voted away as well.

With `min_found` (off by default) a track is culled from the targets, its pixels void, once
`found_after` frames have seen it (its voxels won at least `min_pixels` of their pixels) and it
was found (a segment of the frame joined it) in fewer than that share of them, as ORB-SLAM culls
map points found in too few of the frames that should see them: a segment that a 2D model
hallucinated in one or two frames lives on in the voxels that later views only graze, and
becomes a target in every frame that does (docs/PANOPTIC.md).

In the output a thing track is a segment; the stuff tracks of one class are one segment (a stuff
class is one segment per image), whose id is that of the first track the class was given to.

Without `persistent` (the paper's STL) each call starts afresh: tracks, votes and memory cover
the T frames only. With it the voxel table, the votes, the memory and the tracks' classes live
for the whole sequence: every frame votes once, the first time it is lifted (a keyframe that
comes back in later windows must not outvote the rest), so a voxel's label is the majority of
every view that ever saw it, and track ids are stable over the whole run.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import torch

from panotaichi.config import STLConfig
from panotaichi.stl.hashing import EMPTY, KeyTable, VoteTable, voxel_keys
from panotaichi.types import Category, Frame, PanopticLabels, Segment


class LiftResult(NamedTuple):
    labels: list[PanopticLabels]  # refined labels per frame; ids = track + 1, consistent across them
    confidence: list[np.ndarray]  # (H,W) float32 share of the voxel's votes the winner got, 0 = none
    seconds: float  # wall time of the call
    kernel_seconds: float  # of which in the Taichi hash kernels (back-projection, hashing, vote)
    points: int  # back-projected points (pixels with depth)


def _segment_index(labels: PanopticLabels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H*W,) int64 local segment index (-1 = void), (S,) category ids, (S,) isthing."""
    seg_ids = np.array(sorted(labels.segments), dtype=np.int64)
    flat = labels.ids.reshape(-1).astype(np.int64)
    pos = np.searchsorted(seg_ids, flat)
    pos = np.clip(pos, 0, max(len(seg_ids) - 1, 0))
    found = (seg_ids[pos] == flat) if len(seg_ids) else np.zeros(flat.shape, bool)
    local = np.where(found & (flat != 0), pos, -1)
    cats = np.array([labels.segments[int(i)].category_id for i in seg_ids], dtype=np.int64)
    things = np.array(
        [labels.categories[int(c)].isthing if int(c) in labels.categories else True for c in cats], dtype=bool
    )
    return local, cats, things


class SpatialTemporalLifting:
    """Refines the pseudo-labels of a window of frames; see the module docstring."""

    def __init__(self, cfg: STLConfig, categories: dict[int, Category], device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.categories = categories
        self.device = torch.device(device)
        self.table = KeyTable(1 << 16, self.device)  # voxel keys -> slots
        self.votes = VoteTable(self.device)
        self._reset_memory()

    def _reset_memory(self) -> None:
        self.table.clear()
        self.votes.clear()
        self.memory = np.full(self.table.capacity, -1, dtype=np.int64)  # track per voxel slot
        self.track_thing: list[bool] = []
        self.class_votes: list[dict[int, int]] = []  # per track: category id -> pixels
        self.track_seen: list[int] = []  # per track: frames whose voxels it won (min_pixels of them)
        self.track_found: list[int] = []  # of those, frames with a segment that joined it
        self.voted: set[int] = set()  # frames whose votes (voxels and classes) are in
        self.split_evidence: dict[int, list[int]] = {}  # thing track -> [frames as one segment, as several]
        # stuff category -> the track whose id its segments take (with stuff_by_class, its one track)
        self.stuff_ids: dict[int, int] = {}

    def _new_track(self, isthing: bool) -> int:
        self.track_thing.append(bool(isthing))
        self.class_votes.append({})
        self.track_seen.append(0)
        self.track_found.append(0)
        return len(self.track_thing) - 1

    def _claim(self, overlap: np.ndarray, isthing: bool, category: int) -> int:
        """The track a segment joins, given its pixels' overlap (n_tracks,) with the remembered
        tracks: the most overlapped one if it holds enough of them, else a new track."""
        cfg = self.cfg
        if cfg.claim_same_kind:
            overlap = overlap * (np.asarray(self.track_thing[: len(overlap)], dtype=bool) == isthing)
            if not isthing and cfg.stuff_class_match:
                classes = np.array([self.track_class(t) if self.class_votes[t] else -1 for t in range(len(overlap))])
                overlap = overlap * (classes == category)
        n_known = overlap.sum()
        best = int(overlap.argmax()) if n_known else -1
        if (
            best >= 0
            and overlap[best] >= cfg.min_pixels
            and overlap[best] >= cfg.min_overlap * n_known
            and self.track_thing[best] == isthing
        ):
            return best
        return self._new_track(isthing)

    def _stuff_track(self, category: int) -> int:
        """The one track of a stuff class: a stuff class is one segment per scene."""
        if category not in self.stuff_ids:
            self.stuff_ids[category] = self._new_track(False)
        return self.stuff_ids[category]

    def __call__(self, frames: list[tuple[Frame, np.ndarray]]) -> LiftResult:
        """frames: [(Frame with depth and pseudo_labels, c2w (4,4)), ...], oldest first."""
        start = time.perf_counter()
        cfg = self.cfg
        if not cfg.persistent:
            self._reset_memory()
        h, w = frames[0][0].depth.shape
        depth = torch.from_numpy(np.stack([f.depth for f, _ in frames]).astype(np.float32)).to(self.device)
        c2w = torch.from_numpy(np.stack([np.asarray(p, dtype=np.float32) for _, p in frames])).to(self.device)
        tk = time.perf_counter()
        keys = voxel_keys(depth, c2w, frames[0][0].intrinsics.K, cfg.voxel_size)
        slots_t = self.table.insert(keys)
        if self.table.before_growth is not None:  # the memory and the votes are keyed by slot
            self.memory = self.table.remap(torch.from_numpy(self.memory).to(self.device), fill=-1).cpu().numpy()
            self.votes.remap_voxels(self.table.slot_map())
        kernel_s = time.perf_counter() - tk
        slots = slots_t.cpu().numpy().reshape(len(frames), h * w)

        tracks = np.full((len(frames), h * w), -1, dtype=np.int64)
        new = np.zeros(len(frames), dtype=bool)  # frames voting for the first time
        for t, (frame, _) in enumerate(frames):
            new[t] = frame.index not in self.voted
            if frame.pseudo_labels is not None:
                tracks[t] = self._associate(frame.pseudo_labels, slots[t], bool(new[t]))
            self.voted.add(frame.index)

        # Eq. 12: every voxel takes the majority track of the views that see it. A view votes
        # once: a keyframe in many windows would otherwise outvote the others in the memory.
        tk = time.perf_counter()
        if new.any():
            pick = torch.from_numpy(np.repeat(new, h * w)).to(self.device)
            views = torch.arange(len(frames), device=self.device).repeat_interleave(h * w)
            self.votes.add(slots_t[pick], torch.from_numpy(tracks.reshape(-1)).to(self.device)[pick], views[pick])
        won = self.votes.winners(self.table.capacity)
        kernel_s += time.perf_counter() - tk
        winner, share = won.label.cpu().numpy(), won.share.cpu().numpy()
        total = won.total.cpu().numpy() if cfg.keep_segments else None
        seen = winner >= 0
        self.memory[seen] = winner[seen]

        labels, confidence = [], []
        for t in range(len(frames)):
            s = slots[t]
            at = np.maximum(s, 0)
            refined = tracks[t].copy()
            vox_label = np.where(s >= 0, winner[at], -1)
            take = (vox_label >= 0) & ((refined >= 0) | cfg.fill_void)
            conf = np.zeros(s.shape, np.float32)
            if cfg.keep_segments:
                s_t = slots_t[t * h * w : (t + 1) * h * w]
                own_votes = self._support(s_t, refined)
                kept = self._kept(refined, s, own_votes, self._support(s_t, vox_label))
                take &= ~kept
                conf[kept] = own_votes[kept] / np.maximum(total[at[kept]], 1)
            refined[take] = vox_label[take]
            conf[take] = share[at[take]]
            if cfg.min_found > 0:
                if new[t]:
                    self._count_sightings(tracks[t], vox_label)
                culled = self._culled_at(refined)
                refined[culled], conf[culled] = -1, 0.0
            labels.append(self._to_labels(refined.reshape(h, w)))
            confidence.append(conf.reshape(h, w))
        return LiftResult(labels, confidence, time.perf_counter() - start, kernel_s, int((keys != EMPTY).sum()))

    def _count_sightings(self, own: np.ndarray, vox_label: np.ndarray) -> None:
        """One frame's sightings: the tracks its voxels' winners show and those its segments
        joined, each where it holds at least min_pixels of the frame's pixels. own, vox_label:
        (H*W,) track per pixel, -1 = none."""
        n, least = len(self.track_thing), self.cfg.min_pixels
        found = np.bincount(own[own >= 0], minlength=n) >= least
        seen = found | (np.bincount(vox_label[vox_label >= 0], minlength=n) >= least)
        self.track_seen = (np.asarray(self.track_seen, np.int64) + seen).tolist()
        self.track_found = (np.asarray(self.track_found, np.int64) + found).tolist()

    def _culled_at(self, tracks: np.ndarray) -> np.ndarray:
        """Bool like `tracks` (a track per pixel, -1 = none): pixels whose track was seen in
        found_after frames or more and found in fewer than min_found of them."""
        seen, found = np.asarray(self.track_seen), np.asarray(self.track_found)
        culled = (seen >= self.cfg.found_after) & (found < self.cfg.min_found * seen)
        return (tracks >= 0) & culled[np.maximum(tracks, 0)]

    def _support(self, slots_t: torch.Tensor, tracks: np.ndarray) -> np.ndarray:
        """(M,) votes for each pixel's track (-1 = none) in its voxel (slots_t (M,))."""
        return self.votes.support(slots_t, torch.from_numpy(tracks).to(self.device)).cpu().numpy()

    def _kept(self, own: np.ndarray, slots: np.ndarray, own_votes: np.ndarray, best_votes: np.ndarray) -> np.ndarray:
        """(H*W,) bool: pixels of segments that keep their own track, those with at most half of
        their pixels outvoted (their track has fewer votes in the pixel's voxel than the winner).
        own: (H*W,) the frame's track per pixel (-1 = void); slots, own_votes, best_votes: (H*W,)."""
        placed = (own >= 0) & (slots >= 0)
        n = len(self.track_thing)
        outvoted = np.bincount(own[placed & (own_votes < best_votes)], minlength=n)
        return (own >= 0) & (2 * outvoted <= np.bincount(own[placed], minlength=n))[np.maximum(own, 0)]

    def recall(self, frame: Frame, pose: np.ndarray) -> PanopticLabels:
        """The labels the voxel memory holds for a frame's pixels (a frame lifted before, with
        `persistent`); nothing is associated or voted."""
        depth = torch.from_numpy(frame.depth[None].astype(np.float32)).to(self.device)
        c2w = torch.from_numpy(np.asarray(pose, np.float32)[None]).to(self.device)
        slots = self.table.lookup(voxel_keys(depth, c2w, frame.intrinsics.K, self.cfg.voxel_size)).cpu().numpy()
        tracks = np.where(slots >= 0, self.memory[np.maximum(slots, 0)], -1)
        if self.cfg.min_found > 0:
            tracks[self._culled_at(tracks)] = -1
        return self._to_labels(tracks.reshape(frame.depth.shape))

    def _associate(self, pl: PanopticLabels, slots: np.ndarray, vote: bool) -> np.ndarray:
        """Track of every pixel of one frame (-1 = void); updates the voxel memory and, with
        `vote`, the tracks' class votes."""
        local, cats, things = _segment_index(pl)
        out = np.full(local.shape, -1, dtype=np.int64)
        n_seg = len(cats)
        if n_seg == 0:
            return out
        labelled = local >= 0
        vox_track = np.where(slots >= 0, self.memory[np.maximum(slots, 0)], -1)
        known = labelled & (vox_track >= 0)
        n_tr = max(len(self.track_thing), 1)
        overlap = np.bincount(local[known] * n_tr + vox_track[known], minlength=n_seg * n_tr).reshape(n_seg, n_tr)
        sizes = np.bincount(local[labelled], minlength=n_seg)
        seg_track = np.full(n_seg, -1, dtype=np.int64)
        for j in np.argsort(-sizes, kind="stable"):
            if sizes[j] == 0:
                continue
            if things[j] or not self.cfg.stuff_by_class:
                seg_track[j] = self._claim(overlap[j], bool(things[j]), int(cats[j]))
            else:
                seg_track[j] = self._stuff_track(int(cats[j]))
            if vote or not self.class_votes[seg_track[j]]:
                votes = self.class_votes[seg_track[j]]
                votes[int(cats[j])] = votes.get(int(cats[j]), 0) + int(sizes[j])
        if vote and self.cfg.split_merged:
            self._split_merged(seg_track, sizes, things, cats, local, slots)
        out[labelled] = seg_track[local[labelled]]
        first = labelled & (slots >= 0) & (vox_track < 0)
        self.memory[slots[first]] = out[first]
        return out

    def _split_merged(self, seg_track, sizes, things, cats, local, slots) -> None:
        """A thing track that several segments of one frame joined, in more frames than it was one
        segment, holds objects a view once merged: the smaller segments leave it for tracks of their
        own and take the votes of their voxels with them. seg_track (S,) is updated in place."""
        joined: dict[int, list[int]] = {}
        for j in np.nonzero(things & (sizes >= self.cfg.min_pixels))[0]:
            joined.setdefault(int(seg_track[j]), []).append(int(j))
        for k, segs in joined.items():
            seen = self.split_evidence.setdefault(k, [0, 0])  # frames it was one segment, several
            seen[len(segs) > 1] += 1
            if len(segs) < 2 or seen[1] < 2 or seen[1] <= seen[0]:
                continue
            for j in sorted(segs, key=lambda j: -sizes[j])[1:]:
                new = self._new_track(True)
                seg_track[j] = new
                self.class_votes[new] = {int(cats[j]): int(sizes[j])}
                voxels = np.unique(slots[(local == j) & (slots >= 0)])
                self.memory[voxels] = new
                self.votes.move(torch.from_numpy(voxels), k, new)
            seen[:] = [0, 0]

    def state_dict(self) -> dict:
        """The voxel table, votes and memory (meaningful with `persistent`) and the tracks' votes."""
        v = self.votes
        return {
            "table": self.table.table.clone(),
            "memory": torch.from_numpy(self.memory.copy()),
            "pairs": v.pairs.table.clone(),
            "votes": v.votes.clone(),
            "pixels": v.pixels.clone(),
            "track_thing": list(self.track_thing),
            "class_votes": [dict(c) for c in self.class_votes],
            "track_seen": list(self.track_seen),
            "track_found": list(self.track_found),
            "voted": sorted(self.voted),
            "split_evidence": {k: list(v) for k, v in self.split_evidence.items()},
            "stuff_ids": dict(self.stuff_ids),
        }

    def load_state_dict(self, d: dict) -> None:
        self.table.table = d["table"].to(self.device).clone()
        self.memory = d["memory"].numpy().copy()
        v = self.votes
        v.pairs.table = d["pairs"].to(self.device).clone()
        v.votes, v.pixels = d["votes"].to(self.device).clone(), d["pixels"].to(self.device).clone()
        self.track_thing = list(d["track_thing"])
        self.class_votes = [dict(c) for c in d["class_votes"]]
        zeros = [0] * len(self.track_thing)  # a checkpoint from before the counts
        self.track_seen = list(d.get("track_seen", zeros))
        self.track_found = list(d.get("track_found", zeros))
        self.voted = set(int(i) for i in d["voted"])
        self.split_evidence = {int(k): list(v) for k, v in d.get("split_evidence", {}).items()}
        self.stuff_ids = {int(c): int(t) for c, t in d.get("stuff_ids", {}).items()}

    def track_class(self, track: int) -> int:
        votes = self.class_votes[track]
        return max(votes, key=lambda c: (votes[c], -c))

    def _to_labels(self, refined: np.ndarray) -> PanopticLabels:
        """Labels from a frame's tracks (-1 = void): a thing track is its own segment, the stuff
        tracks of one class are one segment (a stuff class is one segment per image), whose id is
        the first track that class was given to, so it holds across frames too."""
        if not self.track_thing:  # nothing lifted yet: every pixel void
            return PanopticLabels(np.zeros(refined.shape, np.int32), {}, self.categories)
        present = np.unique(refined[refined >= 0])
        ids = np.arange(len(self.track_thing))
        for t in present:
            t = int(t)
            if not self.track_thing[t]:
                ids[t] = self.stuff_ids.setdefault(self.track_class(t), t)
        refined = np.where(refined >= 0, ids[np.maximum(refined, 0)], -1)
        segments = {int(i) + 1: Segment(int(i) + 1, self._id_class(int(i))) for i in np.unique(ids[present])}
        return PanopticLabels((refined + 1).astype(np.int32), segments, self.categories)

    def _id_class(self, i: int) -> int:
        """Class of segment id - 1 = i: a thing track's, or the stuff class whose id it is."""
        if self.track_thing[i]:
            return self.track_class(i)
        return next(c for c, t in self.stuff_ids.items() if t == i)
