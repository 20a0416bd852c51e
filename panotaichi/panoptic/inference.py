"""MaskFormer panoptic post-processing of region masks and classes into one id per pixel.

Regions whose best class is no-object or whose confidence is below `confidence_threshold` are
dropped; every pixel goes to the kept region with the highest score * mask probability; a region
keeps its pixels only where its own probability is >= 0.5 and only if they are at least
`overlap_threshold` of its full mask (else it is mostly covered by others and dropped) and at
least `min_pixels` (a map's fragments: a region that wins a few pixels at an object's edge in
every view); regions of one stuff class merge into one segment. With `stuff_radius` r, the mask
probabilities of stuff regions are first averaged over (2r+1)^2 pixels: where the blend of two
surfaces' embeddings falls in a third stuff region's part of the embedding space, the map
renders that region in scattered pixels over the whole surface (docs/PANOPTIC.md), and a thing's
small parts would not survive the same averaging. Ids: a thing segment is region index + 1, so one id
is one 3D region in every view; a stuff segment is `stuff_id(category)`, also the same in every
view.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from panotaichi.types import Segment


def stuff_id(num_regions: int, class_index: int) -> int:
    """Segment id of the stuff class with index `class_index`: above every region's id."""
    return num_regions + 1 + class_index


def panoptic_inference(
    mask_logits: torch.Tensor,
    class_logits: torch.Tensor,
    class_ids: list[int],
    isthing: list[bool],
    confidence_threshold: float = 0.5,
    overlap_threshold: float = 0.8,
    valid: torch.Tensor | None = None,
    min_pixels: int = 0,
    stuff_radius: int = 0,
    shape: tuple[int, int] | None = None,
):
    """mask_logits (P,N); class_logits (N,K+1); class_ids[k] the category id of class index k;
    isthing[k]; valid (P,) bool pixels that may be labelled (e.g. rendered silhouette > 0.5);
    min_pixels: the fewest pixels a region keeps; shape (H,W) of the P = H*W pixels, needed with
    stuff_radius > 0.
    Returns ids (P,) int32 (0 = void) and {id: Segment}."""
    p_count, n = mask_logits.shape
    if stuff_radius > 0 and (shape is None or shape[0] * shape[1] != p_count):
        raise ValueError(f"stuff_radius needs the image shape of the {p_count} pixels, got {shape}")
    k = class_logits.shape[1] - 1
    with torch.no_grad():
        scores, labels = class_logits.softmax(-1).max(-1)
        keep = (labels != k) & (scores > confidence_threshold)
        ids = np.zeros(p_count, dtype=np.int32)
        segments: dict[int, Segment] = {}
        if not bool(keep.any()):
            return ids, segments
        kept = torch.nonzero(keep).flatten()
        probs = torch.sigmoid(mask_logits[:, kept])  # (P,N')
        if stuff_radius > 0:
            _average_stuff(probs, [not isthing[int(labels[r])] for r in kept.tolist()], stuff_radius, shape)
        if valid is not None:
            probs = probs * valid[:, None].to(probs.dtype)
        owner = (scores[kept][None, :] * probs).argmax(1)  # (P,)
        stuff_area: dict[int, float] = {}
        for j, region in enumerate(kept.tolist()):
            cls = int(labels[region])
            full = probs[:, j] >= 0.5
            mine = (owner == j) & full
            full_area, area = int(full.sum()), int(mine.sum())
            if area == 0 or area < overlap_threshold * full_area or area < min_pixels:
                continue
            sid = region + 1 if isthing[cls] else stuff_id(n, cls)
            ids[mine.cpu().numpy()] = sid
            score = float(scores[region])
            if sid in segments:  # another region of this stuff class: keep the area-weighted score
                old = stuff_area[sid]
                score = (segments[sid].score * old + score * area) / (old + area)
            stuff_area[sid] = stuff_area.get(sid, 0) + area
            segments[sid] = Segment(sid, class_ids[cls], False, score)
        present = set(np.unique(ids).tolist())
        return ids, {i: s for i, s in segments.items() if i in present}


def _average_stuff(probs: torch.Tensor, stuff: list[bool], radius: int, shape: tuple[int, int]) -> None:
    """probs (H*W,N') mask probabilities, in place: the stuff columns averaged over a square window
    of side 2 * radius + 1 (at the image's edges, over the part inside it)."""
    cols = torch.tensor(stuff, dtype=torch.bool, device=probs.device)
    if not bool(cols.any()):
        return
    h, w = shape
    side = 2 * radius + 1
    planes = probs[:, cols].T.reshape(1, -1, h, w)
    planes = F.avg_pool2d(planes, side, stride=1, padding=radius, count_include_pad=False)
    probs[:, cols] = planes.reshape(-1, h * w).T
