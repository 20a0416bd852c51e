"""Which pixels a lifting step scores, with every target segment drawn about equally often.

Drawn uniformly, a step's few thousand pixels hold a ceiling strip or a rug of a few hundred
pixels ten times or not at all, while the wall and the floor fill most of them; the small
segments' masks then learn from almost nothing. Balanced, each target segment's tiles are drawn
with a total weight of one (a tile's weight is the sum over its pixels of one over their
segment's area) and the pixels within the drawn tiles are shared out equally among the
segments, up to what each holds there (water filling). `panoptic.balance` is the share of a
step's tiles and pixels drawn so; the rest are drawn uniformly, as the wall's and the floor's
masks still need most of the pixels to keep their edges.
"""

from __future__ import annotations

import torch


def tile_weights(tile: torch.Tensor, segment: torch.Tensor, occupied: torch.Tensor, groups: int) -> torch.Tensor:
    """tile (L,) each labelled pixel's tile, segment (L,) its target in [0, groups), occupied (M,)
    the sorted tiles holding labelled pixels -> (M,) weights: sum over a tile's pixels of
    1 / their segment's area (each segment's tiles weigh 1 in all)."""
    area = torch.bincount(segment, minlength=groups).clamp_min(1).to(torch.float32)
    per_pixel = 1.0 / area[segment]
    slot = torch.searchsorted(occupied, tile)
    return torch.zeros(len(occupied), dtype=torch.float32, device=tile.device).index_add_(0, slot, per_pixel)


def quota(counts: list[int], n: int) -> int:
    """The largest q with sum(min(c, q) for c in counts) <= n (q >= max(counts): all of them)."""
    done, rest = 0, len(counts)
    for c in sorted(counts):
        if done + c * rest > n:
            return (n - done) // rest
        done += c
        rest -= 1
    return max(counts, default=0)


def balanced_pick(segment: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """segment (C,) target of each candidate pixel -> indices into it of at most n pixels, at
    most q of each segment (`quota`), drawn at random within a segment."""
    if len(segment) <= n:
        return torch.arange(len(segment), device=segment.device)
    perm = torch.randperm(len(segment), generator=gen).to(segment.device)
    seg = segment[perm]
    order = torch.argsort(seg, stable=True)
    counts = torch.bincount(seg)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(seg), device=seg.device) - starts[seg[order]]
    q = quota(counts[counts > 0].tolist(), n)
    return perm[rank < q]


def mixed_tile_weights(tile_weight: torch.Tensor, groups: int, balance: float) -> torch.Tensor:
    """(M,) draw weights of the tiles: `balance` of the mass by segment (tile_weights, which sum
    to `groups`), the rest uniform."""
    m = len(tile_weight)
    return (1.0 - balance) / m + balance * tile_weight / max(groups, 1)


def mixed_pick(segment: torch.Tensor, n: int, balance: float, gen: torch.Generator) -> torch.Tensor:
    """Indices into segment (C,) of at most n pixels: round(balance * n) by `balanced_pick`, the
    rest uniformly from the candidates it left."""
    if len(segment) <= n:
        return torch.arange(len(segment), device=segment.device)
    first = balanced_pick(segment, round(balance * n), gen)
    left = torch.ones(len(segment), dtype=torch.bool, device=segment.device)
    left[first] = False
    rest = left.nonzero()[:, 0]
    more = rest[torch.randperm(len(rest), generator=gen)[: n - len(first)].to(segment.device)]
    return torch.cat([first, more])
