"""`panotaichi synth`: a procedural room rendered along a hand-held path, written in the Replica
layout with panoptic ground truth and noisy pseudo-labels.

Every random draw comes from generators seeded by (seed, purpose[, frame]), so the same
arguments give the same bytes, and a frame's pseudo-labels do not depend on the other frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from panotaichi.config import ReaderConfig, SynthConfig
from panotaichi.errors import UserError
from panotaichi.io.labels import PanopticWriter
from panotaichi.io.scene import output_size
from panotaichi.synth.camera_path import camera_path
from panotaichi.synth.categories import CATEGORY_DICT
from panotaichi.synth.label_noise import pseudo_labels
from panotaichi.synth.replica_layout import ReplicaWriter, prepare_output
from panotaichi.synth.room import generate_room
from panotaichi.synth.room_render import RoomRenderer
from panotaichi.types import Intrinsics

_ROOM, _PATH, _NOISE = 0, 1, 2  # purposes of the seeded generators


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H), parsed as the scene readers parse --size (a UserError when malformed)."""
    if not str(text).strip():
        raise UserError("--size '': expected WxH, e.g. 320x240")
    return output_size(synth_intrinsics(1, 1), ReaderConfig(size=text))


def synth_intrinsics(width: int, height: int) -> Intrinsics:
    """A Replica-like camera (90 degrees horizontal field of view) with the principal point at the
    image centre in this project's convention."""
    return Intrinsics(fx=width / 2, fy=width / 2, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height)


def synth_scene(out_dir: str | Path, cfg: SynthConfig, progress: bool = True, overwrite: bool = False) -> Path:
    """Write the scene of `cfg` into out_dir (absent or empty; with `overwrite`, a folder holding
    an earlier scene); returns out_dir."""
    width, height = parse_size(cfg.size)
    if cfg.frames < 1:
        raise UserError(f"--frames {cfg.frames}: need at least one frame")
    if cfg.noise < 0:
        raise UserError(f"--noise {cfg.noise}: must be >= 0")
    out = prepare_output(out_dir, overwrite)
    intr = synth_intrinsics(width, height)
    room = generate_room(np.random.default_rng([cfg.seed, _ROOM]))
    poses = camera_path(np.random.default_rng([cfg.seed, _PATH]), cfg.frames, room)
    renderer = RoomRenderer(room, intr)
    gt = PanopticWriter(out / "panoptic_gt", CATEGORY_DICT, flush_every=50)
    pred = PanopticWriter(out / "panoptic_pred", CATEGORY_DICT, flush_every=50)
    with ReplicaWriter(out, intr) as rgbd:
        for i in tqdm(range(cfg.frames), desc="synth", unit="frame", disable=not progress):
            color, depth, ids = renderer.render(poses[i])
            stem = f"frame{i:06d}"
            rgbd.write(i, color, depth, poses[i])
            present = {int(k): renderer.segments[int(k)] for k in np.unique(ids) if k != 0}
            gt.write(stem, ids, present, image_id=i)
            p_ids, p_segs = pseudo_labels(
                ids, present, CATEGORY_DICT, np.random.default_rng([cfg.seed, _NOISE, i]), cfg.noise, cfg
            )
            pred.write(stem, p_ids, p_segs, image_id=i)
    gt.close()
    pred.close()
    return out
