"""Configuration in one typed place: frozen dataclasses per stage, dataset presets, overrides.

Precedence, lowest first: the defaults below, the dataset preset, a TOML file (--config FILE),
then command-line overrides (`--set section.field=value` and the dedicated options).
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from panotaichi.errors import ConfigError


@dataclass(frozen=True)
class BackendConfig:
    arch: str = "auto"  # auto | cpu | cuda | vulkan
    threads: int = 0  # Taichi CPU threads; 0 = all cores
    torch_threads: int = 1  # see backend.init for why 1
    offline_cache: bool = True
    pin_workers: bool = True  # CPU: pin Taichi's worker threads one per core (affinity.py)


@dataclass(frozen=True)
class ReaderConfig:
    format: str = "auto"  # auto | replica | tum | 7scenes | scannet | mcap
    start: int = 0
    stride: int = 1
    max_frames: int = 0  # 0 = all
    size: str = ""  # "WxH" to resize; empty = native
    scale: float = 1.0  # alternative to size
    max_width: int = 0  # without size / scale: wider frames are resized down to this width, aspect kept; 0 = any
    skip_bad_frames: bool = False
    prefetch: int = 4  # frames decoded ahead in the background
    replica_center_fix: bool = False  # cx,cy -= 0.5 (see shared/data/README.md)
    register_color: bool = True  # 7-Scenes: resample colour into the depth camera (io/registration.py)


@dataclass(frozen=True)
class MapConfig:
    max_gaussians: int = 4_000_000
    init_opacity: float = 0.5
    init_subsample: int = 1  # one Gaussian per `init_subsample`-th valid pixel in each axis


@dataclass(frozen=True)
class TrackingConfig:
    iterations: int = 40
    lr_rotation: float = 4e-4
    lr_translation: float = 2e-3
    color_weight: float = 0.5  # loss = L1 depth + color_weight * L1 colour
    silhouette_threshold: float = 0.99
    early_stop: bool = True
    early_stop_patience: int = 10
    early_stop_rel_tol: float = 1e-4
    lr_decay: float = 0.5  # after `early_stop_patience` steps without gain: restart at the best pose, lr x this
    max_lr_decays: int = 3  # plateaus handled by a decay; the next one stops (early_stop) or steps on
    normalize_by_silhouette: bool = True  # compare depth/alpha, colour/alpha (unbiased where alpha < 1)
    coarse_iterations: int = 0  # of `iterations`, run first at 1/coarse_factor resolution (coarse-to-fine)
    coarse_factor: int = 2
    cull_margin: float = 0.1  # render the Gaussians within this share of the image size of the predicted view; 0 = all
    use_gt_poses: bool = False  # mapping-only run on the dataset's poses (--gt-poses)
    init: str = "velocity"  # starting guess: velocity (Eq. 8) | odometry (ICP from the last frame, slam/odometry.py)
    odometry_method: str = "point_to_plane"  # point_to_plane | hybrid | intensity (Open3D's)
    odometry_anchor_every: int = 1  # frames between the odometry's reference frames (1: the previous frame)


@dataclass(frozen=True)
class DensifyConfig:
    silhouette_threshold: float = 0.5
    depth_error_factor: float = 50.0  # x median depth error


@dataclass(frozen=True)
class MappingConfig:
    iterations: int = 60
    keyframe_every: int = 5
    every: int = 1  # map every n-th frame and every keyframe; the frames between are tracked only
    window: int = 24  # frames optimised per mapping step (current + best-overlap keyframes)
    ssim_weight: float = 0.2
    color_weight: float = 0.5
    depth_weight: float = 1.0
    lr_means: float = 1e-4
    lr_means_reference_focal: float = 600.0  # lr_means is for this focal length, scaled by it / f; 0 = as is
    lr_colors: float = 2.5e-3
    lr_log_radius: float = 1e-3
    lr_opacity: float = 5e-2
    prune_opacity: float = 0.005
    prune_every: int = 20  # mapping iterations
    prune_max_radius_frac: float = 0.1  # of scene extent
    scene_radius_depth_ratio: float = 3.0  # scene extent = max depth of frame 0 / this (SplaTAM)
    seed: int = 0  # draws of the window view per mapping step, keyframe overlap samples


@dataclass(frozen=True)
class PanopticConfig:
    enabled: bool = True
    num_regions: int = 64  # N
    hidden: int = 64  # H
    weight_ce: float = 1.0  # lambda_3 .. lambda_5 of Eq. 13 (lambda_1, 2: mapping.color_weight, depth_weight)
    weight_dice: float = 1.0
    weight_focal: float = 20.0
    warmup_iterations: int = 100
    warmup_frames: int = 5
    lr_semantic: float = 5e-3
    lr_head: float = 1e-3
    confidence_threshold: float = 0.5
    overlap_threshold: float = 0.8
    min_area: float = 0.001  # at inference, regions holding less of the image are void
    stuff_radius: int = 4  # at inference, stuff masks averaged over (2r+1)^2 pixels (0: off)
    iterations: int = 30  # per lifting call after the warm-up
    no_object_weight: float = 0.1  # CE weight of the no-object class (MaskFormer's eos_coef)
    sample_pixels: int = 4096  # labelled pixels drawn per view and iteration (0: all of them, Eq. 13)
    replay_views: int = 3  # keyframes from outside the window added to each lifting call's views
    final_passes: int = 3  # at the end of a run, each keyframe trained on this many times more (0: off)
    anchor_tracks: bool = True  # bind an STL track to its matched region for good (persistent STL only)
    anchor_after: int = 3  # frames a track is matched in before it is bound
    views_per_step: int = 1  # of the T views, scored per iteration, taken in turn (0: all T, Eq. 13)
    sample_tiles: float = 1.0  # share of a view's labelled tiles rendered per iteration (1: all)
    balance: float = 0.5  # share of the tiles and pixels drawn by sqrt(segment area) rather than area
    min_target_pixels: int = 16  # smaller target segments are ignored
    lr_sem_radius: float = 1e-3
    lr_sem_opacity: float = 5e-2
    silhouette_threshold: float = 0.5  # rendered semantic alpha below it is void at inference
    seed: int = 0


@dataclass(frozen=True)
class SegmentConfig:
    """The 2D segmentation stage (`stream --segment`, `panotaichi label`)."""

    segmenter: str = ""  # a built-in name or module:attribute; empty = the scene's panoptic_pred/ labels
    stuff: str = "auto"  # geometry | none | auto (geometry with a built-in segmenter, none with the user's)
    confidence: float = 0.25  # detections scored below it are dropped
    iou: float = 0.45  # non-maximum suppression overlap
    image_size: int = 640  # the model's input: the longer image side, in pixels


@dataclass(frozen=True)
class STLConfig:
    enabled: bool = True
    frames: int = 4  # T
    voxel_size: float = 0.05  # S_n, metres
    persistent: bool = True  # a voxel memory over the whole sequence (False: the paper's T-frame STL)
    min_overlap: float = 0.5  # share of a segment's already-labelled voxels a track needs to claim it
    min_pixels: int = 20  # and at least this many pixels
    fill_void: bool = True  # void pixels with depth take their voxel's label
    stuff_by_class: bool = False  # a stuff segment joins its class's one track, not the voxels' track
    split_merged: bool = True  # a thing track several segments of a frame join, more often than one, splits
    soft: bool = True  # targets weighted by the voxel's vote share (Eq. 12's mean); False: 0/1
    claim_same_kind: bool = True  # a segment's overlap counts only tracks of its kind (thing / stuff)
    stuff_class_match: bool = True  # with claim_same_kind: a stuff segment's only tracks of its class
    keep_segments: bool = False  # a segment keeps its pixels unless most are outvoted (False: Eq. 12 per pixel)
    min_found: float = 0.0  # a track found in fewer of the frames that see it is void in the targets (0: off)
    found_after: int = 5  # frames that see a track before min_found applies to it


@dataclass(frozen=True)
class PipelineConfig:
    sequential: bool = False
    queue_size: int = 2
    checkpoint_every: int = 25  # frames
    fail_at: str = ""  # "STAGE:FRAME" raises in that stage at that frame (tests crash safety)
    overlap: bool = True  # track frame t+1 while frame t is mapped (against the map before t)
    shed_lifting: bool = True  # threaded: lift the newest of the frames waiting, skip the older
    shed_max_run: int = 1  # at most this many frames in a row go unlifted (0 = no bound)


@dataclass(frozen=True)
class RecordConfig:
    map_points_every: int = 10  # frames
    renders_every: int = 1  # frames: the map's colour, depth and panoptic renders (the inputs go every frame)
    spawn: bool = False
    connect: str = ""  # address of a running viewer; empty = none
    mcap: str = ""  # also write an MCAP here
    jpeg_quality: int = 90  # colour images in the .rrd as JPEG; 0 = raw
    map_points_max: int = 200_000  # Gaussian centres logged at most (every k-th beyond)


@dataclass(frozen=True)
class EvalConfig:
    eval_every: int = 1
    max_time_diff: float = 0.01  # trajectory association tolerance, in the timestamps' unit (evo's default)
    id_gap: int = 10  # frames between the two views of the cross-view id consistency
    covisible_depth_tol: float = 0.05  # relative depth agreement that makes a pixel co-visible


@dataclass(frozen=True)
class SynthConfig:
    """`panotaichi synth`: the scene, and the rates of the 2D label-noise model at --noise 1
    (every probability and amplitude is multiplied by --noise, probabilities capped at 1)."""

    seed: int = 0
    frames: int = 300
    size: str = "320x240"
    noise: float = 1.0
    miss_small: float = 0.5  # P(a thing under small_area of the image is missed -> void)
    small_area: float = 0.01  # fraction of the image
    miss_any: float = 0.04  # P(any thing is missed)
    merge: float = 0.25  # P(two touching things are merged into one segment)
    split: float = 0.15  # P(a thing is split in two along a random line)
    confuse_thing: float = 0.15  # P(a thing's class flips to a confusable one, drawn per frame)
    confuse_stuff: float = 0.05
    morph: float = 0.3  # P(a thing is eroded or dilated)
    morph_px: float = 2.0  # largest erosion / dilation radius, pixels at 320 wide
    warp_px: float = 2.0  # boundary wobble amplitude (a smooth random displacement), pixels at 320 wide
    boundary_void: float = 0.3  # P(a frame gets a one-pixel void band along its boundaries)
    spurious: float = 0.7  # mean number of hallucinated segments per frame
    min_area: float = 0.0004  # segments under this fraction of the image are dropped (times --noise)


@dataclass(frozen=True)
class Config:
    backend: BackendConfig = field(default_factory=BackendConfig)
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    map: MapConfig = field(default_factory=MapConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    panoptic: PanopticConfig = field(default_factory=PanopticConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)
    stl: STLConfig = field(default_factory=STLConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Per-dataset presets: SplaTAM's settings for Replica, TUM and ScanNet; 7-Scenes, which SplaTAM
# does not run, takes TUM's (the same Kinect-style sensor data); the synthetic scenes Replica's.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "replica": {"tracking": {"iterations": 40}, "mapping": {"iterations": 60}},
    "synthetic": {"tracking": {"iterations": 40}, "mapping": {"iterations": 60}},
    "tum": {
        "tracking": {"iterations": 200, "lr_rotation": 2e-3, "lr_translation": 2e-3},
        "mapping": {"iterations": 30},
    },
    "7scenes": {
        "tracking": {"iterations": 200, "lr_rotation": 2e-3, "lr_translation": 2e-3},
        "mapping": {"iterations": 30},
    },
    "scannet": {  # SplaTAM's ScanNet settings
        "tracking": {"iterations": 100, "lr_rotation": 5e-4, "lr_translation": 5e-4},
        "mapping": {"iterations": 30, "window": 10},
    },
    "mcap": {},
}


# The budgets `stream --budget` chooses between (auto: cpu when Taichi runs on the CPU), a layer
# between the dataset preset and --config. "paper" is the presets' settings as they are. "cpu"
# is the cheapest that still tracks well on two cores (the figures are in docs/PERFORMANCE.md):
# frames at most 320 px wide; on rendered depth (Replica, synthetic) tracking starts from RGB-D
# odometry to a reference frame renewed every 5th and refines it by one step of a tenth of the
# usual size against the map, SplaTAM's mapping cut to 8 iterations;
# half the lifting steps, each scoring 2048 pixels of an eighth of the view's labelled tiles and
# rendering only those tiles; the map's renders recorded every 5th frame. On real sensor data,
# where odometry starts no closer than constant velocity, tracking keeps constant velocity and
# more iterations with a loss led by depth (configs/cpu-fast-real.toml says why).
REAL_LAYOUTS = ("tum", "7scenes", "scannet", "mcap")
BUDGETS = ("auto", "paper", "cpu")
_CPU_BUDGET: dict[str, dict[str, Any]] = {
    "reader": {"max_width": 320},
    "mapping": {"iterations": 8},
    "panoptic": {"iterations": 15, "sample_pixels": 2048, "sample_tiles": 0.125},
    "record": {"renders_every": 5},
}
_CPU_BUDGET_RENDERED: dict[str, dict[str, Any]] = {
    # one step, a tenth of SplaTAM's: the odometry's guess (to a reference frame every 5th) is far
    # closer than constant velocity's, and more steps against the map moved it away (0.26 against
    # 0.44 cm of ATE with 3 steps, docs/PERFORMANCE.md)
    "tracking": {
        "init": "odometry",
        "odometry_anchor_every": 5,
        "iterations": 2,
        "coarse_iterations": 0,
        "lr_rotation": 4e-5,
        "lr_translation": 2e-4,
    },
}
_CPU_BUDGET_REAL: dict[str, dict[str, Any]] = {
    # half the iterations that sharpen the map by 0.6-1.5 dB: as well tracked in 2.3x less time
    "tracking": {"iterations": 20, "coarse_iterations": 12, "color_weight": 0.1},
    "mapping": {"iterations": 8},
}


def budget_overrides(budget: str, layout: str | None) -> dict[str, dict[str, Any]]:
    """The overrides of a resolved budget ("paper" or "cpu") for a scene layout."""
    if budget not in BUDGETS[1:]:
        raise ConfigError(f"budget {budget!r}: expected one of {', '.join(BUDGETS[1:])}")
    if budget == "paper":
        return {}
    out = {sec: dict(values) for sec, values in _CPU_BUDGET.items()}
    for sec, values in (_CPU_BUDGET_REAL if layout in REAL_LAYOUTS else _CPU_BUDGET_RENDERED).items():
        out.setdefault(sec, {}).update(values)
    return out


def _coerce(value: Any, like: Any, where: str) -> Any:
    """Convert a TOML or command-line value to the type of the default `like`."""
    try:
        if isinstance(like, bool):
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(like, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(like, float):
            return float(value)
        return str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected {type(like).__name__}, got {value!r}") from None


# Options earlier versions wrote into RUN/config.toml that no longer exist: skipped when read from
# a file, so that such runs still resume.
RETIRED = {"panoptic.weight_color", "panoptic.weight_depth", "record.enabled"}


def apply_overrides(
    cfg: Config, overrides: dict[str, dict[str, Any]], source: str = "override", from_file: bool = False
) -> Config:
    """Return cfg with {section: {field: value}} applied; unknown names and values out of range
    (`validate`) are ConfigErrors. from_file: RETIRED options are skipped."""
    sections = {f.name: f for f in fields(cfg)}
    new = {}
    for sec, values in overrides.items():
        if sec not in sections:
            raise ConfigError(f"{source}: unknown section [{sec}] (known: {', '.join(sections)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{sec}] must be a table")
        current = new.get(sec, getattr(cfg, sec))
        known = {f.name for f in fields(current)}
        changes = {}
        for k, v in values.items():
            if from_file and f"{sec}.{k}" in RETIRED:
                continue
            if k not in known:
                raise ConfigError(f"{source}: unknown option {sec}.{k} (known: {', '.join(sorted(known))})")
            changes[k] = _coerce(v, getattr(current, k), f"{source}: {sec}.{k}")
        new[sec] = replace(current, **changes)
    return validate(replace(cfg, **new))


def parse_set(items: list[str]) -> dict[str, dict[str, str]]:
    """['tracking.iterations=100', ...] -> {'tracking': {'iterations': '100'}}."""
    out: dict[str, dict[str, str]] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        sec, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ConfigError(f"--set {item!r}: expected section.field=value")
        out.setdefault(sec, {})[name] = value
    return out


# Counts that must be at least 1 (every other integer field must be at least 0).
AT_LEAST_ONE = {
    "reader.stride",
    "mapping.keyframe_every",
    "mapping.every",
    "mapping.window",
    "panoptic.num_regions",
    "panoptic.hidden",
    "panoptic.anchor_after",
    "stl.frames",
    "pipeline.queue_size",
    "eval.eval_every",
    "eval.id_gap",
    "tracking.coarse_factor",
    "segment.image_size",
    "record.renders_every",
    "tracking.odometry_anchor_every",
}
FRACTIONS = {
    "segment.confidence",
    "segment.iou",
    "panoptic.confidence_threshold",
    "panoptic.min_area",
    "panoptic.balance",
    "map.init_opacity",
}
POSITIVE_FRACTIONS = {"panoptic.sample_tiles"}
CHOICES = {
    "tracking.init": ("velocity", "odometry"),
    "tracking.odometry_method": ("point_to_plane", "hybrid", "intensity"),
}


def validate(cfg: Config) -> Config:
    """cfg, or a ConfigError naming the first field out of its range."""
    for sec in fields(cfg):
        section = getattr(cfg, sec.name)
        for f in fields(section):
            key, v = f"{sec.name}.{f.name}", getattr(section, f.name)
            if isinstance(v, bool):
                continue
            if key in CHOICES and v not in CHOICES[key]:
                raise ConfigError(f"{key} = {v!r}: expected one of {', '.join(CHOICES[key])}")
            low = 1 if key in AT_LEAST_ONE else 0
            if isinstance(v, int) and v < low:
                raise ConfigError(f"{key} = {v}: must be at least {low}")
            if key in FRACTIONS and not 0.0 <= v <= 1.0:
                raise ConfigError(f"{key} = {v}: must lie in [0, 1]")
            if key in POSITIVE_FRACTIONS and not 0.0 < v <= 1.0:
                raise ConfigError(f"{key} = {v}: must lie in (0, 1]")
    return cfg


def load_config(
    path: str | Path | None = None,
    preset: str | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    budget: str = "paper",
) -> Config:
    """Defaults <- preset <- budget ("paper": none, "cpu") <- TOML file <- overrides."""
    cfg = Config()
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
        cfg = apply_overrides(cfg, PRESETS[preset], f"preset {preset}")
    if budget != "paper":
        cfg = apply_overrides(cfg, budget_overrides(budget, preset), f"budget {budget}")
    if path:
        p = Path(path)
        if not p.is_file():
            raise ConfigError("config file not found", p)
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"not valid TOML: {e}", p) from None
        cfg = apply_overrides(cfg, data, str(p), from_file=True)
    if overrides:
        cfg = apply_overrides(cfg, overrides)
    return cfg


def save_config(cfg: Config, path: str | Path) -> None:
    """Write cfg as TOML (flat tables of scalars, so no TOML writer is needed)."""
    lines = []
    for sec, values in cfg.to_dict().items():
        lines.append(f"[{sec}]")
        for k, v in values.items():
            if isinstance(v, bool):
                lines.append(f"{k} = {'true' if v else 'false'}")
            elif isinstance(v, (int, float)):
                lines.append(f"{k} = {v!r}")
            else:
                lines.append(f"{k} = {str(v)!r}".replace("'", '"'))
        lines.append("")
    Path(path).write_text("\n".join(lines))
