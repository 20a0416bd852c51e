"""A scene as the rest of panotaichi sees it: sliced, resized, labelled frames, decoded ahead."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import NamedTuple

import numpy as np

from panotaichi.config import ReaderConfig
from panotaichi.errors import ConfigError, InputError
from panotaichi.io.images import resize_color, resize_nearest
from panotaichi.io.labels import PanopticFolder
from panotaichi.io.layouts import Entry, Source, first_decoded
from panotaichi.io.prefetch import Prefetcher
from panotaichi.io.registration import StoredColor, register_color
from panotaichi.types import Category, Frame, Intrinsics, PanopticLabels

log = logging.getLogger(__name__)

PRED_DIR = "panoptic_pred"
GT_DIR = "panoptic_gt"
MIN_SIDE = 8  # pixels: a smaller frame leaves the tracker too few to align


MIN_VALID_DEPTH = 0.005  # of the pixels: below it a frame cannot be tracked or mapped (a blank sensor frame)


def _check_depth_coverage(depth: np.ndarray, e: Entry, root: Path) -> None:
    valid = float(np.count_nonzero(depth > 0)) / max(depth.size, 1)
    if valid < MIN_VALID_DEPTH:
        raise InputError(
            f"the depth of {e.name} is valid at {valid:.1%} of its pixels (a blank frame); "
            f"--skip-bad-frames passes over such frames",
            e.depth if isinstance(e.depth, Path) else root,
        )


class PoseCheck(NamedTuple):
    lost: int  # frames whose ground truth is marked lost (NaN / inf): tracked, not scored
    broken: int  # frames whose pose is not a rigid transform, skipped under skip_bad_frames


def output_size(native: Intrinsics, cfg: ReaderConfig) -> tuple[int, int]:
    """(width, height) the frames are resized to: --size WxH, else --scale, else native down to
    max_width."""
    if cfg.size:
        w, sep, h = cfg.size.lower().partition("x")
        try:
            width, height = int(w), int(h)
        except ValueError:
            width = height = 0
        if not sep or width <= 0 or height <= 0:
            raise ConfigError(f"--size {cfg.size!r}: expected WxH with positive integers, e.g. 320x240")
        if min(width, height) < MIN_SIDE:
            raise ConfigError(f"--size {cfg.size!r}: frames need at least {MIN_SIDE} pixels a side")
        return width, height
    if cfg.scale <= 0:
        raise ConfigError(f"--scale {cfg.scale}: must be positive")
    if cfg.scale == 1.0:
        if 0 < cfg.max_width < native.width:
            return cfg.max_width, max(MIN_SIDE, round(native.height * cfg.max_width / native.width))
        return native.width, native.height
    size = round(native.width * cfg.scale), round(native.height * cfg.scale)
    if min(size) < MIN_SIDE:
        raise ConfigError(
            f"--scale {cfg.scale:g}: gives {size[0]}x{size[1]} frames; they need at least {MIN_SIDE} pixels a side"
        )
    return size


class Scene:
    """The frames of one scene after --start/--stride/--max-frames, at the output size.

    `len(scene)` frames; `scene.frame(i)` decodes frame i (0 <= i < len) now; iterating decodes
    `cfg.prefetch` frames ahead on a background thread. Under `skip_bad_frames`, iteration skips
    a frame whose files are bad with a warning and counts it in `scene.skipped` (its index is
    then missing from the sequence); otherwise the InputError stops it.

    Colour from a camera beside the depth camera (`Source.color_camera`) is registered into the
    depth camera, and so are the label files, which share the stored colour's pixels
    (`scene.stored`). With `keep_stored_color` set, each frame also carries the colour as stored
    (`Frame.stored_color`, native size), for a segmenter to label.
    """

    def __init__(self, source: Source, cfg: ReaderConfig, pseudo_labels: bool = True):
        if cfg.start < 0 or cfg.stride < 1 or cfg.max_frames < 0:
            raise ConfigError(
                f"reader: need start >= 0, stride >= 1, max_frames >= 0 "
                f"(got {cfg.start}, {cfg.stride}, {cfg.max_frames})"
            )
        self._src = source
        self.cfg = cfg
        self.layout = source.layout
        self.root = source.root
        n_all = len(source.entries)
        if cfg.start >= n_all:
            raise ConfigError(f"--start {cfg.start} is past the last frame ({n_all} frames in {source.root})")
        entries = source.entries[cfg.start :: cfg.stride]
        self.entries: list[Entry] = entries[: cfg.max_frames] if cfg.max_frames else entries
        self.native_frames = n_all
        self.native_intrinsics = source.intrinsics
        self.details = dict(source.details)
        w, h = output_size(source.intrinsics, cfg)
        self.intrinsics = (
            source.intrinsics.resized(w, h)
            if (w, h) != (source.intrinsics.width, source.intrinsics.height)
            else source.intrinsics
        )
        self.has_poses = source.has_poses
        self.stored = StoredColor(source.color_camera, (source.intrinsics.width, source.intrinsics.height))
        self.keep_stored_color = False
        self._pred, self._pred_stems = self._labels(PRED_DIR) if pseudo_labels else (None, set())
        self._gt, self._gt_stems = self._labels(GT_DIR)
        self.has_pseudo_labels = self._pred is not None
        self.has_gt_labels = self._gt is not None
        # The label set the map learns (pseudo-labels); ground truth's when there are none.
        folder = self._pred or self._gt
        self.categories: dict[int, Category] | None = None if folder is None else folder.categories
        self.skipped = 0
        self._open: set[Prefetcher] = set()

    def _labels(self, sub: str) -> tuple[PanopticFolder | None, set[str]]:
        folder = self.root / sub
        if not folder.is_dir():
            return None, set()
        labels = PanopticFolder(folder)
        return labels, set(labels.names())

    def __len__(self) -> int:
        return len(self.entries)

    # ---------------------------------------------------------------- decoding one frame

    def _load_labels(
        self, folder: PanopticFolder | None, stems: set[str], e: Entry, native: tuple[int, int], depth: np.ndarray
    ) -> PanopticLabels | None:
        if folder is None or e.name not in stems:
            return None  # this frame is not annotated
        lab = folder.load(e.name)
        h, w = lab.ids.shape
        # Labels may come at another resolution (ScanNet's colour size); the same aspect is required.
        if abs(w / h - native[0] / native[1]) > 0.01 * native[0] / native[1]:
            raise InputError(
                f"label image is {w}x{h}, which does not fit frames of {native[0]}x{native[1]}",
                folder.folder / f"{e.name}.png",
            )
        lab.ids = self.stored.ids_to_frame(lab.ids, depth, self.intrinsics)
        return lab

    def frame(self, i: int) -> Frame:
        """Decode frame i of the sliced sequence; InputError when one of its files is bad."""
        if not 0 <= i < len(self.entries):
            raise IndexError(f"frame {i} out of range (scene has {len(self.entries)})")
        e = self.entries[i]
        stored, depth_native, pose = self._src.load(e)
        _check_depth_coverage(depth_native, e, self.root)
        native = (stored.shape[1], stored.shape[0])
        cam = self._src.color_camera
        color = stored if cam is None else register_color(stored, depth_native, self.native_intrinsics, cam)
        W, H = self.intrinsics.width, self.intrinsics.height
        depth = np.ascontiguousarray(resize_nearest(depth_native, W, H), dtype=np.float32)
        return Frame(
            index=i,
            frame_id=e.frame_id,
            timestamp=e.timestamp,
            name=e.name,
            color=resize_color(color, W, H),
            depth=depth,
            intrinsics=self.intrinsics,
            pose_gt=pose,
            pseudo_labels=self._load_labels(self._pred, self._pred_stems, e, native, depth),
            gt_labels=self._load_labels(self._gt, self._gt_stems, e, native, depth),
            stored_color=stored if self.keep_stored_color else None,
        )

    # ---------------------------------------------------------------- streaming

    def __iter__(self):
        pf = Prefetcher(self.frame, range(len(self.entries)), self.cfg.prefetch, recoverable=InputError)
        self._open.add(pf)
        try:
            for i, frame, err in pf:
                if err is None:
                    yield frame
                elif self.cfg.skip_bad_frames and isinstance(err, InputError):
                    self.skipped += 1
                    log.warning("skipping frame %s (%d skipped so far): %s", self.entries[i].name, self.skipped, err)
                else:
                    raise err
        finally:
            pf.close()
            self._open.discard(pf)

    def identity(self) -> dict:
        """What tells this scene from another whatever the slicing and size (a run keeps it in
        scene.json): layout, camera, the frame names and the first readable frame's depth, hashed."""
        names = [e.name for e in self._src.entries]
        K = self.native_intrinsics
        depth = self._first_depth()
        return {
            "layout": self.layout,
            "frames": len(names),
            "first": names[0],
            "last": names[-1],
            "names_sha1": hashlib.sha1("\n".join(names).encode()).hexdigest()[:16],
            "first_depth_sha1": hashlib.sha1(np.ascontiguousarray(depth).tobytes()).hexdigest()[:16],
            "camera": [round(float(v), 3) for v in (K.fx, K.fy, K.cx, K.cy)],
            "size": [K.width, K.height],
        }

    def check_poses(self) -> PoseCheck:
        """Read every frame's ground-truth pose (no images decoded): how many are lost (not finite,
        so those frames have no ground truth) and broken. A broken one raises its InputError
        unless skip_bad_frames, which will skip that frame."""
        lost = broken = 0
        if self.has_poses:
            for e in self.entries:
                try:
                    lost += self._src.pose(e) is None
                except InputError:
                    if not self.cfg.skip_bad_frames:
                        raise
                    broken += 1
        return PoseCheck(lost, broken)

    def _first_depth(self) -> np.ndarray:
        """The native depth of the first frame that decodes among the first few (a bad frame 0
        is for skip_bad_frames to pass over, not the fingerprint to fail on)."""
        return first_decoded(self._src.entries, lambda e: self._src.load(e)[1])

    def depth_range(self, samples: int = 5) -> tuple[float, float] | None:
        """(min, max) valid depth in metres over `samples` frames spread over the sequence; None if all
        invalid. Under skip_bad_frames a bad sampled frame is passed over."""
        picks = np.unique(np.linspace(0, len(self) - 1, min(samples, len(self))).round().astype(int))
        lo, hi = np.inf, -np.inf
        for i in picks:
            try:
                d = self.frame(int(i)).depth
            except InputError:
                if not self.cfg.skip_bad_frames:
                    raise
                continue
            valid = d[d > 0]
            if valid.size:
                lo, hi = min(lo, float(valid.min())), max(hi, float(valid.max()))
        return None if lo > hi else (lo, hi)

    def close(self) -> None:
        """Stop any prefetch thread still running and release the source."""
        for pf in list(self._open):
            pf.close()
        self._open.clear()
        self._src.close()

    def __enter__(self) -> "Scene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
