"""Scoring a run folder (FORMATS.md) against its scene's ground truth, from files only.

What is scored, when both sides exist:

- `RUN/trajectory.txt` (TUM) against the scene's ground-truth poses, associated by timestamp:
  `ate_rmse_cm` (after the SE(3) Umeyama alignment), `ate_rmse_unaligned_cm`, `ate_pairs`, and
  the frame-to-frame step error `step_error_max_cm` and `step_error_rmse_cm`.
- `RUN/panoptic/` (COCO panoptic) against the scene's `panoptic_gt/`: `miou`, `pq`, `sq`, `rq`
  (and `pq_th`/`pq_st` ... for things and stuff), `pq_scene` (and `sq_scene`, `rq_scene`,
  `pq_scene_th`, `pq_scene_st`: stuff is one segment per class, as in Panoptic Lifting); and,
  where the scene has depth and ground-truth poses, `id_consistency` (frames `id_gap` apart,
  pixels labelled in both views) and `id_consistency_any` (a pixel labelled in one view only
  counts as disagreeing); these need no label ground truth.
- `RUN/renders/`, the render convention below: `psnr`, `ssim` (over the whole image) and
  `depth_l1_cm` (over pixels with valid ground-truth depth; pixels the renderer left empty count).

A metric whose inputs are absent is left out, never filled in. `metrics.json` in the run folder
is not read: everything is recomputed from the files.

Render convention (the SLAM and pipeline rooms write it with `write_render`):
    RUN/renders/<frame name>.png        colour, 8-bit RGB PNG
    RUN/renders/<frame name>.depth.png  depth, 16-bit PNG, value = metres * 6553.5 (0 = empty)
where <frame name> is the stem the labels use (`frame000012`, `frame-000012`).

Resolution: the scene is opened at the size of the run's outputs (a run made with `--size
320x240` is scored at 320x240 against the resized ground truth) unless the reader options set
a size; outputs of another size are an error.
"""

from __future__ import annotations

import logging
import math
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from panotaichi.config import EvalConfig, ReaderConfig
from panotaichi.errors import InputError, UserError
from panotaichi.eval.image import MeanAccumulator, depth_l1, psnr, ssim
from panotaichi.eval.panoptic import (
    ConfusionAccumulator,
    IdConsistencyAccumulator,
    PanopticAccumulator,
    ScenePanopticAccumulator,
)
from panotaichi.eval.trajectory import trajectory_errors
from panotaichi.geometry import read_tum_trajectory
from panotaichi.io import open_scene
from panotaichi.io.images import read_color, read_depth_png
from panotaichi.io.labels import PanopticFolder
from panotaichi.io.scene_record import mismatch, read_record, scene_record
from panotaichi.types import Frame, PanopticLabels

log = logging.getLogger(__name__)

TRAJECTORY = "trajectory.txt"
PANOPTIC_DIR = "panoptic"
RENDERS_DIR = "renders"
RENDER_DEPTH_SCALE = 6553.5  # uint16 value per metre: 0.15 mm steps, up to 10 m


def render_paths(run_dir: str | Path, name: str) -> tuple[Path, Path]:
    """(colour PNG, depth PNG) of frame `name` under the render convention."""
    d = Path(run_dir) / RENDERS_DIR
    return d / f"{name}.png", d / f"{name}.depth.png"


def write_render(run_dir: str | Path, name: str, color: np.ndarray, depth: np.ndarray | None = None) -> None:
    """Write one frame's render. color (H,W,3) uint8 RGB or float in [0,1]; depth (H,W) metres."""
    cpath, dpath = render_paths(run_dir, name)
    cpath.parent.mkdir(parents=True, exist_ok=True)
    color = np.asarray(color)
    if color.dtype != np.uint8:
        color = np.clip(np.rint(np.asarray(color, np.float64) * 255), 0, 255).astype(np.uint8)
    if not cv2.imwrite(str(cpath), np.ascontiguousarray(color[..., ::-1])):
        raise OSError(f"could not write {cpath}")
    if depth is not None:
        raw = np.clip(np.rint(np.asarray(depth, np.float64) * RENDER_DEPTH_SCALE), 0, 65535).astype(np.uint16)
        if not cv2.imwrite(str(dpath), raw):
            raise OSError(f"could not write {dpath}")


def _check_size(shape: tuple[int, ...], frame: Frame, path: Path) -> None:
    H, W = frame.depth.shape
    if shape[:2] != (H, W):
        raise InputError(
            f"is {shape[1]}x{shape[0]} but the scene's frames are {W}x{H} (score at the run's size with --size)", path
        )


def _first_output_size(run_dir: Path, labels: PanopticFolder | None) -> tuple[int, int] | None:
    """(width, height) of the first panoptic PNG or render of the run, if any."""
    candidates = [labels.folder / f"{n}.png" for n in labels.names()[:1]] if labels is not None else []
    candidates += sorted((run_dir / RENDERS_DIR).glob("*.png"))[:1]
    for path in candidates:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return img.shape[1], img.shape[0]
    return None


class _LabelScores:
    """The label metrics of one prediction stream, fed frame by frame."""

    def __init__(self, K, cfg: EvalConfig, with_geometry: bool):
        self.confusion = self.pq = self.pq_scene = None  # made with the first ground truth's label set
        self.ids = IdConsistencyAccumulator(K, cfg.id_gap, cfg.covisible_depth_tol) if with_geometry else None
        self.frames = 0

    def update(self, frame: Frame, pred: PanopticLabels, where: Path) -> None:
        gt = frame.gt_labels
        if gt is not None:
            if self.pq is None:
                self.confusion = ConfusionAccumulator(gt.categories)
                self.pq = PanopticAccumulator(gt.categories)
                self.pq_scene = ScenePanopticAccumulator(gt.categories)
            try:
                self.confusion.update(gt.semantic(), pred.semantic())
                self.pq.update(gt, pred)
                self.pq_scene.update(gt, pred)
            except ValueError as e:  # a category the ground truth's label set lacks
                raise InputError(str(e), where) from None
        if self.ids is not None and frame.pose_gt is not None:
            self.ids.update(pred.ids, frame.depth, frame.pose_gt, index=frame.index)
        self.frames += 1

    def result(self, per_class: bool = False) -> dict:
        out: dict = {}
        if self.pq is not None and self.pq.frames:
            out["miou"] = self.confusion.miou()
            r = self.pq.result()
            for k in ("pq", "sq", "rq", "pq_th", "sq_th", "rq_th", "pq_st", "sq_st", "rq_st"):
                out[k] = r[k]
            s = self.pq_scene.result()
            if per_class:
                out["per_class"] = self._per_class(r["per_class"], s["per_class"])
            out["pq_scene"], out["sq_scene"], out["rq_scene"] = s["pq"], s["sq"], s["rq"]
            # things carry the cross-view test: stuff is one segment per class at scene level too
            out["pq_scene_th"], out["pq_scene_st"] = s["pq_th"], s["pq_st"]
            out["label_frames"] = self.pq.frames
        if self.ids is not None:
            r = self.ids.result()
            if r["pairs"]:
                out["id_consistency"] = 100.0 * r["share"]
                out["id_consistency_any"] = 100.0 * r["share_any"]
                out["id_consistency_pairs"] = r["pairs"]
                out["id_gap"] = r["gap"]
        return {k: v for k, v in out.items() if v is not None}

    def _per_class(self, frame_pq: dict, scene_pq: dict) -> dict:
        """Class name -> IoU and PQ/SQ/RQ/TP/FP/FN (per frame) and scene-level PQ, present classes only."""
        ious = self.confusion.iou()
        cats = self.pq.counts.categories
        out = {}
        for cid in sorted(set(ious) | set(frame_pq)):
            row = {"iou": 100.0 * ious[cid]} if cid in ious else {}
            row.update(frame_pq.get(cid, {}))
            if cid in scene_pq:
                row["pq_scene"] = scene_pq[cid]["pq"]
            out[cats[cid].name] = row
        return out


def _scene_reader_cfg(cfg_reader: ReaderConfig | None, size: tuple[int, int] | None) -> ReaderConfig:
    cfg = cfg_reader or ReaderConfig()
    if size is not None and not cfg.size and cfg.scale == 1.0:
        cfg = replace(cfg, size=f"{size[0]}x{size[1]}")
    return cfg


def _frames(scene, progress: bool, what: str):
    return tqdm(scene, total=len(scene), desc=what, unit="frame", file=sys.stderr, disable=not progress, leave=False)


def evaluate_run(
    run_dir: str | Path,
    scene_dir: str | Path,
    cfg_reader: ReaderConfig | None = None,
    cfg_eval: EvalConfig | None = None,
    progress: bool = True,
    per_class: bool = False,
) -> dict:
    """Score the run folder against the scene's ground truth; the dict has only the keys that apply
    (with `per_class`, also "per_class": class name -> its IoU and PQ figures).

    Frames scored for labels and renders: those the run wrote, among every `eval_every`-th frame
    of the (sliced) scene; their number is "frames". The trajectory is scored over all its poses
    that associate with a ground-truth pose ("ate_pairs").
    """
    run_dir, cfg = Path(run_dir), cfg_eval or EvalConfig()
    if cfg.eval_every < 1:
        raise UserError(f"--eval-every {cfg.eval_every}: must be >= 1")
    if not run_dir.is_dir():
        raise InputError("run folder not found", run_dir)
    labels = PanopticFolder(run_dir / PANOPTIC_DIR) if (run_dir / PANOPTIC_DIR).is_dir() else None
    traj_path = run_dir / TRAJECTORY
    has_renders = (run_dir / RENDERS_DIR).is_dir()
    if labels is None and not traj_path.is_file() and not has_renders:
        raise InputError(f"nothing to score: no {TRAJECTORY}, {PANOPTIC_DIR}/ or {RENDERS_DIR}/", run_dir)
    size = _first_output_size(run_dir, labels)
    out: dict = {}
    with open_scene(scene_dir, _scene_reader_cfg(cfg_reader, size)) as scene:
        why = mismatch(read_record(run_dir), scene_record(scene, scene_dir, None))
        if why:
            log.warning("%s was %s: its scores compare two different scenes", run_dir, why)
        scores = _LabelScores(scene.intrinsics.K, cfg, scene.has_poses) if labels is not None else None
        psnr_acc, ssim_acc, dl1 = MeanAccumulator(), MeanAccumulator(), MeanAccumulator()
        stamps, poses, scored = [], [], 0
        for frame in _frames(scene, progress, "eval"):
            if frame.pose_gt is not None:
                stamps.append(frame.timestamp)
                poses.append(frame.pose_gt)
            if frame.index % cfg.eval_every:
                continue
            used = False
            if labels is not None and labels.has(frame.name):
                pred = labels.load(frame.name)
                where = labels.folder / f"{frame.name}.png"
                _check_size(pred.ids.shape, frame, where)
                scores.update(frame, pred, where)
                used = True
            cpath, dpath = render_paths(run_dir, frame.name)
            if cpath.is_file():
                color = read_color(cpath)
                _check_size(color.shape, frame, cpath)
                img, gt_img = color / 255.0, frame.color / 255.0
                psnr_acc.add(psnr(img, gt_img))
                ssim_acc.add(ssim(img, gt_img))
                used = True
            if dpath.is_file():
                depth = read_depth_png(dpath, RENDER_DEPTH_SCALE)
                _check_size(depth.shape, frame, dpath)
                dl1.add(100.0 * depth_l1(depth, frame.depth))
                used = True
            scored += used
        if labels is not None and scores.frames == 0:
            raise InputError(
                f"none of the run's {len(labels.names())} label images is named after a scored "
                f"frame of {scene.root} (e.g. {labels.names()[:1]})",
                labels.folder,
            )
    if traj_path.is_file() and poses:
        t_est, p_est = read_tum_trajectory(traj_path)
        try:
            ate = trajectory_errors(t_est, p_est, np.array(stamps), np.array(poses), cfg.max_time_diff)
        except ValueError as e:
            raise InputError(f"{e} (the run's timestamps should be the frames' own, FORMATS.md)", traj_path) from None
        out.update({("ate_pairs" if k == "pairs" else k): v for k, v in ate.items()})
    for key, acc in (("psnr", psnr_acc), ("ssim", ssim_acc), ("depth_l1_cm", dl1)):
        if acc.mean() is not None:
            out[key] = acc.mean()
    if scores is not None:
        out.update(scores.result(per_class))
    if not out:
        raise InputError(
            f"nothing to score: the scene {scene_dir} has no ground truth for what the run wrote "
            f"(poses for {TRAJECTORY}, panoptic_gt/ or poses for {PANOPTIC_DIR}/, frames for "
            f"{RENDERS_DIR}/)",
            run_dir,
        )
    out["frames"] = scored
    return out


def evaluate_labels(
    scene_dir: str | Path,
    which: str = "pred",
    cfg_reader: ReaderConfig | None = None,
    cfg_eval: EvalConfig | None = None,
    progress: bool = True,
    per_class: bool = False,
) -> dict:
    """Score the scene's own labels (`which` = "pred": the pseudo-labels; "gt": ground truth
    against itself) against its panoptic_gt/, with the same label metrics as evaluate_run."""
    if which not in ("pred", "gt"):
        raise ValueError(f"which must be 'pred' or 'gt', got {which!r}")
    cfg = cfg_eval or EvalConfig()
    if cfg.eval_every < 1:
        raise UserError(f"--eval-every {cfg.eval_every}: must be >= 1")
    with open_scene(scene_dir, cfg_reader or ReaderConfig()) as scene:
        has = scene.has_pseudo_labels if which == "pred" else scene.has_gt_labels
        if not has:
            raise InputError(f"scene has no panoptic_{which}/ labels to score", scene.root)
        if not scene.has_gt_labels and not scene.has_poses:
            raise InputError(
                "scene has neither panoptic_gt/ nor poses: nothing to score the labels against", scene.root
            )
        scores = _LabelScores(scene.intrinsics.K, cfg, scene.has_poses)
        where = scene.root / f"panoptic_{which}"
        for frame in _frames(scene, progress, f"eval panoptic_{which}"):
            pred = frame.pseudo_labels if which == "pred" else frame.gt_labels
            if frame.index % cfg.eval_every or pred is None:
                continue
            scores.update(frame, pred, where)
    out = scores.result(per_class)
    out["frames"] = scores.frames
    return out


def format_table(scores: dict) -> str:
    """The scores as aligned `name  value unit` lines, in a fixed order."""
    rows = [
        ("ate_rmse_cm", "ATE RMSE", "cm"),
        ("ate_rmse_unaligned_cm", "ATE RMSE (unaligned)", "cm"),
        ("ate_pairs", "poses associated", ""),
        ("step_error_max_cm", "step error, worst", "cm"),
        ("step_error_rmse_cm", "step error RMSE", "cm"),
        ("psnr", "PSNR", "dB"),
        ("ssim", "SSIM", ""),
        ("depth_l1_cm", "depth L1", "cm"),
        ("miou", "mIoU", "%"),
        ("pq", "PQ", "%"),
        ("sq", "SQ", "%"),
        ("rq", "RQ", "%"),
        ("pq_th", "PQ things", "%"),
        ("pq_st", "PQ stuff", "%"),
        ("pq_scene", "PQ scene-level", "%"),
        ("sq_scene", "SQ scene-level", "%"),
        ("rq_scene", "RQ scene-level", "%"),
        ("pq_scene_th", "PQ scene-level things", "%"),
        ("pq_scene_st", "PQ scene-level stuff", "%"),
        ("id_consistency", "id consistency", "%"),
        ("id_consistency_any", "id consistency (+void)", "%"),
        ("id_consistency_pairs", "id consistency pairs", ""),
        ("id_gap", "id consistency gap", "frames"),
        ("label_frames", "frames with labels", ""),
        ("frames", "frames scored", ""),
    ]
    lines = []
    for key, name, unit in rows:
        if key not in scores:
            continue
        v = scores[key]
        text = (
            str(v) if isinstance(v, int) else ("inf" if math.isinf(v) else f"{v:.4f}" if key == "ssim" else f"{v:.2f}")
        )
        lines.append(f"{name:<24}{text:>10} {unit}".rstrip())
    if "per_class" in scores:
        lines.append("")
        lines.append(f"{'class':<16}{'IoU':>7}{'PQ':>7}{'SQ':>7}{'RQ':>7}{'TP':>6}{'FP':>6}{'FN':>6}{'PQscene':>9}")
        for name, row in scores["per_class"].items():
            num = [f"{row[k]:7.1f}" if k in row else f"{'-':>7}" for k in ("iou", "pq", "sq", "rq")]
            cnt = [f"{row[k]:6d}" if k in row else f"{'-':>6}" for k in ("tp", "fp", "fn")]
            scene = f"{row['pq_scene']:9.1f}" if "pq_scene" in row else f"{'-':>9}"
            lines.append(f"{name[:15]:<16}{''.join(num)}{''.join(cnt)}{scene}")
    return "\n".join(lines)


def json_ready(scores: dict) -> dict:
    """Non-finite floats become null (strict JSON has no inf; a PSNR of inf = identical images)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in scores.items()}
