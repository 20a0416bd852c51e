"""Where a labeller's frames go: a COCO panoptic folder that says what made it and can be continued."""

from __future__ import annotations

from pathlib import Path

from panotaichi.config import SegmentConfig
from panotaichi.errors import UserError
from panotaichi.io.labels import JSON_NAME, PanopticWriter, read_written
from panotaichi.segment.labeler import FrameLabeler


def provenance(labeler: FrameLabeler, cfg: SegmentConfig) -> dict:
    """panoptic.json's "info": what made the labels, so a folder is continued only by the same."""
    return {
        "segmenter": cfg.segmenter,
        "stuff": "geometry" if labeler.stuff else "none",
        "confidence": cfg.confidence,
        "iou": cfg.iou,
        "image_size": cfg.image_size,
        "note": "per-frame ids, made by panotaichi",
    }


def label_writer(folder: Path, labeler: FrameLabeler, cfg: SegmentConfig, force: bool) -> PanopticWriter:
    """A writer into `folder` that keeps the frames an identical earlier labelling wrote there;
    UserError when the folder holds labels made otherwise, unless `force` (then they are replaced)."""
    info = provenance(labeler, cfg)
    old, annotations = read_written(folder)
    if force:
        annotations = []
        (folder / JSON_NAME).unlink(missing_ok=True)
    elif (folder / JSON_NAME).is_file() and old != info:
        made = ", ".join(f"{k} {v}" for k, v in old.items() if k != "note") or "another tool"
        raise UserError(f"holds labels made by {made}; pass --force to replace them", folder)
    return PanopticWriter(folder, labeler.categories, flush_every=1, info=info, annotations=annotations)
