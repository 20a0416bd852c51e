"""The scenes of a batch, their run folders, and what each needs this time."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from panotaichi.errors import UserError

# What a run folder needs, decided from its files (the `stream --resume` rules).
NEW, RESUME, COMPLETE = "new", "resume", "complete"
# A run folder holds a run once stream wrote one of these (pipeline/run.py's rule).
RUN_MARKERS = ("recording.rrd", "checkpoint.pt", "scene.json")


@dataclass(frozen=True)
class Job:
    """One scene's stream: everything its task needs, in plain values (it travels to a worker)."""

    name: str
    scene: str  # absolute path
    run_dir: str  # absolute path
    mode: str  # NEW or RESUME
    evaluate: bool  # the scene has ground truth: stream --eval
    options: tuple[str, ...] = ()  # stream options passed on
    cpus: float = 1
    gpus: float = 0
    batch_id: str = ""


def read_list(path: str | Path) -> list[str]:
    """The scene paths of a --list file: one a line; blank lines and `#` comments skipped."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise UserError(f"--list: cannot read it ({e.strerror or e})", path) from None
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(line)
    return out


def unique_scenes(paths: list[str]) -> list[Path]:
    """Absolute paths, in the order given, each once."""
    seen, out = set(), []
    for p in paths:
        a = Path(p).expanduser().absolute()
        if a not in seen:
            seen.add(a)
            out.append(a)
    return out


def run_names(scenes: list[Path]) -> list[str]:
    """A run folder name per scene: the scene's own name, or `parent-name` where two scenes
    share one (ScanNet's scene0000_00/ under two roots, TUM sequences called rgbd/)."""

    def base(p: Path) -> str:
        return p.name.removesuffix(".mcap") or "scene"

    counts: dict[str, int] = {}
    for p in scenes:
        counts[base(p)] = counts.get(base(p), 0) + 1
    names = [base(p) if counts[base(p)] == 1 else f"{p.parent.name}-{base(p)}" for p in scenes]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        raise UserError(
            f"two scenes would share the run folder {clash[0]!r}: give scenes whose names (or "
            f"parent folder and name) differ, or run them in two batches"
        )
    return names


def run_state(run_dir: Path) -> str:
    """COMPLETE when metrics.json says so, RESUME when the folder holds a run, else NEW."""
    metrics = run_dir / "metrics.json"
    if metrics.is_file():
        try:
            if json.loads(metrics.read_text()).get("status") == "complete":
                return COMPLETE
        except (OSError, ValueError):
            pass
    return RESUME if any((run_dir / m).exists() for m in RUN_MARKERS) else NEW


def read_metrics(run_dir: Path) -> dict | None:
    try:
        return json.loads((Path(run_dir) / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
