"""A fixed-capacity open-addressing hash set of int64 keys in Taichi, plus voxel keys of pixels.

Why open addressing with `atomic_min` instead of Taichi's sparse SNodes: sparse SNodes need a
bounded index space (a scene's voxel grid is not known in advance), do not run on Vulkan, and
their structure cannot be cleared cheaply between calls; a flat table of int64 keys is one
tensor, cleared with a fill, and works wherever 64-bit atomics do (CPU, CUDA).

Insertion is lock-free with only `atomic_min` (Taichi has no compare-and-swap): empty slots hold
EMPTY (the largest int64); a thread carrying key k probes linearly from k's home slot and does
old = atomic_min(slot, k). old == k or old == EMPTY: done. old < k: the slot keeps old, go on.
old > k: k displaced old, so the thread now carries old onward (old's probe path runs through
this slot, so continuing at the next slot is valid for it). Slots only ever decrease and never
empty again, so every key stays reachable from its home without passing an empty slot, and a
key sits in at most one slot (any carrier of k passing a slot before k's position finds it
already < k). Lookups probe from home until they meet the key or an empty slot.
"""

from typing import NamedTuple

import taichi as ti
import torch

from panotaichi import backend

EMPTY = (1 << 63) - 1  # key of an empty slot, also the key of "no point" (invalid depth)
_BIAS = 1 << 20  # voxel coordinates in [-2^20, 2^20) pack into 21 bits each
# splitmix64's finaliser: every key bit reaches the low bits the mask keeps (bit j of a plain
# product depends only on key bits 0..j, so the x of a voxel key, its high bits, barely mattered).
_MIX1 = 0xBF58476D1CE4E5B9
_MIX2 = 0x94D049BB133111EB
_LABEL_BITS = 24  # pair key = voxel slot << 24 | label
_MAX_LABEL = (1 << _LABEL_BITS) - 1
_VIEW_BITS = 6  # triple key = pair key << 6 | view: at most 64 views per call
_MAX_COUNT = (1 << 16) - 1  # votes and pixels saturate here in the packed winner (see _best_label)


@ti.func
def _home(key, mask):
    h = ti.cast(key, ti.u64)
    h = (h ^ (h >> ti.u64(30))) * ti.u64(_MIX1)
    h = (h ^ (h >> ti.u64(27))) * ti.u64(_MIX2)
    h = h ^ (h >> ti.u64(31))
    return ti.cast(h & ti.cast(mask, ti.u64), ti.i64)


@ti.kernel
def _insert(
    keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
    table: ti.types.ndarray(dtype=ti.i64, ndim=1),
    overflow: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    mask = ti.cast(table.shape[0] - 1, ti.i64)
    for i in keys:
        k = keys[i]
        if k != ti.i64(EMPTY):
            s = _home(k, mask)
            steps = ti.i64(0)
            while steps <= mask:
                seen = table[s]  # a plain read first: most points find their voxel already there
                if seen == k:
                    break
                if seen > k:  # slots only decrease, so seen < k needs no atomic: it stays < k
                    old = ti.atomic_min(table[s], k)
                    if old == k or old == ti.i64(EMPTY):
                        break
                    if old > k:
                        k = old
                s = (s + 1) & mask
                steps += 1
            if steps > mask:
                overflow[0] = 1


@ti.kernel
def _lookup(
    keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
    table: ti.types.ndarray(dtype=ti.i64, ndim=1),
    slots: ti.types.ndarray(dtype=ti.i64, ndim=1),
):
    mask = ti.cast(table.shape[0] - 1, ti.i64)
    for i in keys:
        k = keys[i]
        found = ti.i64(-1)
        if k != ti.i64(EMPTY):
            s = _home(k, mask)
            steps = ti.i64(0)
            while steps <= mask:
                t = table[s]
                if t == k:
                    found = s
                    break
                if t == ti.i64(EMPTY):
                    break
                s = (s + 1) & mask
                steps += 1
        slots[i] = found


@ti.kernel
def _voxel_keys(
    depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
    c2w: ti.types.ndarray(dtype=ti.f32, ndim=3),
    kinv: ti.types.ndarray(dtype=ti.f32, ndim=1),
    inv_voxel: ti.f32,
    keys: ti.types.ndarray(dtype=ti.i64, ndim=1),
):
    # Eq. 11: P = E^-1 G^-1 d p, then quantise to the voxel grid
    n_t, h, w = depth.shape[0], depth.shape[1], depth.shape[2]
    for t, r, c in ti.ndrange(n_t, h, w):
        d = depth[t, r, c]
        key = ti.i64(EMPTY)
        if d > 0:
            xc = (kinv[0] * c + kinv[1]) * d  # kinv = (1/fx, -cx/fx, 1/fy, -cy/fy)
            yc = (kinv[2] * r + kinv[3]) * d
            vox = ti.Vector([0, 0, 0], dt=ti.i64)
            for a in ti.static(range(3)):
                p = c2w[t, a, 0] * xc + c2w[t, a, 1] * yc + c2w[t, a, 2] * d + c2w[t, a, 3]
                vox[a] = ti.cast(ti.floor(p * inv_voxel), ti.i64) + _BIAS
            key = (vox[0] << ti.i64(42)) | (vox[1] << ti.i64(21)) | vox[2]
        keys[(t * h + r) * w + c] = key


@ti.kernel
def _count(
    slots: ti.types.ndarray(dtype=ti.i64, ndim=1),
    weights: ti.types.ndarray(dtype=ti.i32, ndim=1),
    counts: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    for i in slots:
        if slots[i] >= 0:
            ti.atomic_add(counts[slots[i]], weights[i])


@ti.kernel
def _best_label(
    table: ti.types.ndarray(dtype=ti.i64, ndim=1),
    votes: ti.types.ndarray(dtype=ti.i32, ndim=1),
    pixels: ti.types.ndarray(dtype=ti.i32, ndim=1),
    best: ti.types.ndarray(dtype=ti.i64, ndim=1),
    total: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    # pair key = voxel slot << 24 | label. best[voxel] = max over its labels of
    # votes (16 bits) << 47 | pixels (16 bits) << 31 | label: most votes, then most pixels
    for s in table:
        k = table[s]
        if k != ti.i64(EMPTY):
            vox = k >> ti.i64(_LABEL_BITS)
            lab = k & ti.i64(_MAX_LABEL)
            v = ti.cast(ti.min(votes[s], _MAX_COUNT), ti.i64)
            px = ti.cast(ti.min(pixels[s], _MAX_COUNT), ti.i64)
            ti.atomic_max(best[vox], (v << ti.i64(47)) | (px << ti.i64(31)) | lab)
            ti.atomic_add(total[vox], votes[s])


def _pow2_at_least(n: int) -> int:
    return 1 << max(4, int(n - 1).bit_length())


class KeyTable:
    """Open-addressing set of int64 keys; capacity is a power of two and doubles on overflow.

    `insert(keys)` adds keys (EMPTY entries are skipped) and returns the slot of every key
    (-1 for EMPTY). Slots stay valid until the table grows: after an insert that grew it,
    `before_growth` holds the table as it was, so holders of slot-aligned data can `remap`.
    """

    def __init__(self, capacity: int, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.table = torch.full((_pow2_at_least(capacity),), EMPTY, dtype=torch.int64, device=self.device)
        self.before_growth: torch.Tensor | None = None

    @property
    def capacity(self) -> int:
        return int(self.table.shape[0])

    def clear(self) -> None:
        self.table.fill_(EMPTY)

    def occupied(self) -> int:
        return int((self.table != EMPTY).sum())

    def _try_insert(self, keys: torch.Tensor) -> bool:
        overflow = torch.zeros(1, dtype=torch.int32, device=self.device)
        backend.launch(_insert, keys, self.table, overflow)
        return int(overflow[0]) == 0

    def insert(self, keys: torch.Tensor, max_load: float = 0.5) -> torch.Tensor:
        """keys (M,) int64 -> slots (M,) int64. Grows first when the table would pass max_load."""
        keys = keys.to(self.device, torch.int64).contiguous()
        self.before_growth = None
        bound = self.occupied() + int(keys.shape[0])
        if bound > max_load * self.capacity:
            self._grow(_pow2_at_least(int(bound / max_load)))
        while not self._try_insert(keys):  # only when max_load >= 1 lets the table fill up
            self._grow(self.capacity * 2)
        return self.lookup(keys)

    def lookup(self, keys: torch.Tensor) -> torch.Tensor:
        keys = keys.to(self.device, torch.int64).contiguous()
        slots = torch.empty_like(keys)
        backend.launch(_lookup, keys, self.table, slots)
        return slots

    def _grow(self, capacity: int) -> None:
        old = self.table
        if self.before_growth is None:
            self.before_growth = old
        self.table = torch.full((capacity,), EMPTY, dtype=torch.int64, device=self.device)
        live = old[old != EMPTY].contiguous()
        if not self._try_insert(live):
            # Cannot happen at half load with working 64-bit atomics; seen on Mesa's software
            # Vulkan, whose i64 atomic_min does not take effect.
            raise RuntimeError(
                f"voxel hash insertion failed at {len(live)}/{capacity} slots on Taichi's "
                f"{backend.info().arch} backend (64-bit atomics not working?); "
                "use --arch cpu or cuda"
            )

    def slot_map(self) -> torch.Tensor:
        """(old_capacity,) int64: the current slot of each slot of `before_growth` (-1 = was empty)."""
        old = self.before_growth
        out = torch.full(old.shape, -1, dtype=torch.int64, device=self.device)
        live = old != EMPTY
        out[live] = self.lookup(old[live].contiguous())
        return out

    def remap(self, data: torch.Tensor, fill=0) -> torch.Tensor:
        """Move slot-aligned data (old_capacity, ...) of `before_growth` to the current slots."""
        if self.before_growth is None:
            return data
        moved = self.slot_map()
        live = moved >= 0
        out = torch.full((self.capacity, *data.shape[1:]), fill, dtype=data.dtype, device=self.device)
        out[moved[live]] = data[live]
        return out


def voxel_keys(depth: torch.Tensor, c2w: torch.Tensor, K, voxel_size: float) -> torch.Tensor:
    """Voxel key of every pixel of T frames (EMPTY where depth is 0).

    depth (T,H,W) float32 metres; c2w (T,4,4) camera-to-world; K (3,3). Returns (T*H*W,) int64.
    """
    depth = depth.to(torch.float32).contiguous()
    c2w = c2w.to(depth.device, torch.float32).contiguous()
    fx, fy, cx, cy = float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2])
    kinv = torch.tensor([1 / fx, -cx / fx, 1 / fy, -cy / fy], dtype=torch.float32, device=depth.device)
    keys = torch.empty(depth.numel(), dtype=torch.int64, device=depth.device)
    backend.launch(_voxel_keys, depth, c2w, kinv, 1.0 / float(voxel_size), keys)
    return keys


class Winners(NamedTuple):
    label: torch.Tensor  # (V,) int64 winning label per voxel, -1 where no votes
    share: torch.Tensor  # (V,) float32 the winner's votes / all votes there (0 where none)
    total: torch.Tensor  # (V,) int32 all votes in the voxel


class VoteTable:
    """Votes for (voxel, label) pairs, in Taichi hash tables, accumulated over `add` calls.

    A view casts one vote (times its weight) for each label it shows in a voxel, however many of
    its pixels fall there: a close view puts many pixels in a voxel that a far one hits with a
    few, and should not outvote it for that. Pixels are counted too, to break ties.
    """

    def __init__(self, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.pairs = KeyTable(1 << 16, self.device)  # voxel slot << 24 | label
        self.votes = torch.zeros(self.pairs.capacity, dtype=torch.int32, device=self.device)
        self.pixels = torch.zeros_like(self.votes)
        self._triples = KeyTable(1 << 16, self.device)  # scratch: (pair, view) of one call

    def clear(self) -> None:
        self.pairs.clear()
        self.votes.zero_()
        self.pixels.zero_()

    def _insert_pairs(self, keys: torch.Tensor) -> torch.Tensor:
        slots = self.pairs.insert(keys)
        if self.pairs.before_growth is not None:
            self.votes = self.pairs.remap(self.votes)
            self.pixels = self.pairs.remap(self.pixels)
        return slots

    def add(
        self, slots: torch.Tensor, labels: torch.Tensor, views: torch.Tensor, view_weights: torch.Tensor | None = None
    ) -> None:
        """slots (M,) int64 voxel slot per point (-1 = none); labels (M,) int64 in [0, 2^24) or -1
        (no vote); views (M,) int64 in [0, 64): the view of each point; view_weights (V,) int32."""
        voting = (slots >= 0) & (labels >= 0)
        none = torch.full_like(slots, EMPTY)
        pair_keys = torch.where(voting, (slots << _LABEL_BITS) | labels, none)
        pair_slots = self._insert_pairs(pair_keys)
        backend.launch(_count, pair_slots, torch.ones_like(slots, dtype=torch.int32), self.pixels)
        self._triples.clear()
        self._triples.insert(torch.where(voting, (pair_keys << _VIEW_BITS) | views, none))
        triples = self._triples.table[self._triples.table != EMPTY]
        view = triples & ((1 << _VIEW_BITS) - 1)
        n_views = int(view.max()) + 1 if len(view) else 1
        weights = (
            torch.ones(n_views, dtype=torch.int32, device=self.device)
            if view_weights is None
            else view_weights.to(self.device, torch.int32)
        )
        backend.launch(_count, self.pairs.lookup(triples >> _VIEW_BITS), weights[view].contiguous(), self.votes)

    def move(self, voxels: torch.Tensor, old: int, new: int) -> None:
        """Hand the votes and pixels for label `old` in `voxels` (V,) int64 slots to label `new`."""
        if len(voxels) == 0:
            return
        voxels = voxels.to(self.device, torch.int64)
        dst = self._insert_pairs((voxels << _LABEL_BITS) | new)  # first: growth re-slots the pairs
        src = self.pairs.lookup((voxels << _LABEL_BITS) | old)
        has = src >= 0
        src, dst = src[has], dst[has]
        for counts in (self.votes, self.pixels):
            counts.index_add_(0, dst, counts[src])
            counts[src] = 0

    def winners(self, n_voxels: int) -> Winners:
        """Each voxel's winning label, its share of the votes and all votes there."""
        best = torch.full((n_voxels,), -1, dtype=torch.int64, device=self.device)
        total = torch.zeros(n_voxels, dtype=torch.int32, device=self.device)
        backend.launch(_best_label, self.pairs.table, self.votes, self.pixels, best, total)
        has = best >= 0
        label = torch.where(has, best & _MAX_LABEL, torch.full_like(best, -1))
        share = torch.where(
            has,
            (best >> 47).to(torch.float32) / total.clamp(min=1).to(torch.float32),
            torch.zeros(n_voxels, device=self.device),
        )
        return Winners(label, share, total)

    def support(self, slots: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """(M,) int32 votes for label `labels[i]` in voxel `slots[i]` (0 where none or -1)."""
        asked = (slots >= 0) & (labels >= 0)
        keys = torch.where(asked, (slots << _LABEL_BITS) | labels.clamp(min=0), torch.full_like(slots, EMPTY))
        pair = self.pairs.lookup(keys)
        return torch.where(pair >= 0, self.votes[pair.clamp(min=0)], torch.zeros_like(pair, dtype=torch.int32))

    def remap_voxels(self, voxel_map: torch.Tensor) -> None:
        """The voxel table was rehashed: voxel_map (old_capacity,) int64 gives each old slot's new one."""
        live = self.pairs.table != EMPTY
        keys = self.pairs.table[live]
        moved = (voxel_map[keys >> _LABEL_BITS] << _LABEL_BITS) | (keys & _MAX_LABEL)
        votes, pixels = self.votes[live], self.pixels[live]
        self.clear()
        slots = self._insert_pairs(moved)
        self.votes[slots] = votes
        self.pixels[slots] = pixels


def majority_vote(
    slots: torch.Tensor,
    labels: torch.Tensor,
    n_voxels: int,
    views: torch.Tensor | None = None,
    view_weights: torch.Tensor | None = None,
):
    """Per-voxel winning label in one go (Eq. 12's mean of one-hot predictions, arg-maxed): see
    VoteTable. Without `views` every point is its own view, i.e. one vote per pixel."""
    table = VoteTable(slots.device)
    if views is None:
        table.add(slots, labels, torch.zeros_like(slots))
        table.votes.copy_(table.pixels)  # one vote per pixel
    else:
        table.add(slots, labels, views, view_weights)
    won = table.winners(n_voxels)
    return won.label, won.share
