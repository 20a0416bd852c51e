"""Which pixels a lifting step scores, with small target segments drawn up.

Drawn uniformly, a step's few thousand pixels hold a rug of a few hundred pixels ten times or
not at all, while the wall and the floor fill most of them; the small segments' masks then
learn from almost nothing. Balanced, a segment is drawn in proportion to the square root of its
area instead of its area: its tiles weigh sqrt(area) in all (a tile's weight is the sum over its
pixels of area^-1/2 of their segment), and within the drawn tiles the pixels go to the segments
by the same rule, up to what each holds there. Equal shares drew up the pseudo-labels'
hallucinated segments as much as the real small ones (docs/PANOPTIC.md). `panoptic.balance` is
the share of a step's tiles and pixels drawn so; the rest are drawn uniformly.
"""

from __future__ import annotations

import torch


def tile_weights(tile: torch.Tensor, segment: torch.Tensor, occupied: torch.Tensor, groups: int) -> torch.Tensor:
    """tile (L,) each labelled pixel's tile, segment (L,) its target in [0, groups), occupied (M,)
    the sorted tiles holding labelled pixels -> (M,) weights: sum over a tile's pixels of
    area^-1/2 of their segment (each segment's tiles weigh sqrt(area) in all)."""
    area = torch.bincount(segment, minlength=groups).clamp_min(1).to(torch.float32)
    per_pixel = area[segment].rsqrt()
    slot = torch.searchsorted(occupied, tile)
    return torch.zeros(len(occupied), dtype=torch.float32, device=tile.device).index_add_(0, slot, per_pixel)


def balanced_pick(segment: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """segment (C,) target of each candidate pixel -> indices into it of at most n pixels, each
    segment's share in proportion to the square root of its count (all of it where that is
    more), drawn at random within a segment."""
    if len(segment) <= n:
        return torch.arange(len(segment), device=segment.device)
    perm = torch.randperm(len(segment), generator=gen).to(segment.device)
    seg = segment[perm]
    order = torch.argsort(seg, stable=True)
    counts = torch.bincount(seg)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(seg), device=seg.device) - starts[seg[order]]
    # the k-th pixel of a segment of c comes at k / sqrt(c): the n first give shares ~ sqrt(c)
    key = rank.to(torch.float32) / counts[seg].to(torch.float32).sqrt()
    return perm[torch.topk(key, n, largest=False).indices]


def mixed_tile_weights(tile_weight: torch.Tensor, balance: float) -> torch.Tensor:
    """(M,) draw weights of the tiles, summing to 1: `balance` of the mass as tile_weights, the
    rest uniform."""
    return (1.0 - balance) / len(tile_weight) + balance * tile_weight / tile_weight.sum().clamp_min(1e-12)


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
