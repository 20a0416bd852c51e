"""The run folder: making it, telling whether it holds a run, clearing it, where to resume.

The files a run writes are listed in run.py's docstring and FORMATS.md.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from tqdm import tqdm

from panotaichi.errors import UserError
from panotaichi.pipeline.checkpoint import load_checkpoint

RRD = "recording.rrd"


def say(msg: str) -> None:
    tqdm.write(msg, file=sys.stderr)


def check_writable(path: Path, what: str) -> None:
    """UserError unless a file can be created at `path` (its folder exists and takes writes)."""
    folder = path.parent if str(path.parent) else Path(".")
    probe = folder / f".{path.name}.write-test"
    try:
        if path.is_dir():
            raise UserError(f"{what}: is a folder, not a file", path)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"{what}: cannot write here ({e.strerror or e})", path) from None


def make_run_dir(run_dir: Path) -> None:
    """Create the run folder; UserError (one line) when it cannot be made or written."""
    if run_dir.exists() and not run_dir.is_dir():
        raise UserError("is a file, not a run folder: pass another --out", run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the run folder ({e.strerror or e})", run_dir) from None
    check_writable(run_dir / "config.toml", "the run folder")


RUN_FILES = ("config.toml", "scene.json", "trajectory.txt", "checkpoint.pt", "map.ply", "metrics.json")
RUN_FOLDERS = ("renders", "panoptic", "panoptic_pred")


def holds_a_run(run_dir: Path) -> bool:
    return any((run_dir / name).exists() for name in (RRD, "checkpoint.pt", "scene.json"))


def clear_run(run_dir: Path) -> None:
    """Delete the files a run writes in run_dir (--force); anything else there stays."""
    if not holds_a_run(run_dir):
        return
    try:
        for path in [*(run_dir / f for f in RUN_FILES), *run_dir.glob("recording*.rrd")]:
            path.unlink(missing_ok=True)
        for sub in RUN_FOLDERS:
            shutil.rmtree(run_dir / sub, ignore_errors=True)
    except OSError as e:
        raise UserError(f"--force: cannot delete the run there ({e.strerror or e})", run_dir) from None


def resume_point(run_dir: Path) -> dict | None:
    """The checkpoint to continue from; None for a run killed before it wrote one, which then
    starts over in its folder (its partial recording is dropped: every frame is redone)."""
    if not (run_dir / "checkpoint.pt").exists() and (run_dir / "config.toml").is_file():
        say(f"{run_dir}: the run stopped before its first checkpoint; starting it over from frame 0")
        (run_dir / RRD).unlink(missing_ok=True)
        return None
    return load_checkpoint(run_dir)


def low_on_space(folder: Path, margin: int = 16 << 20) -> bool:
    try:
        return shutil.disk_usage(folder).free < margin
    except OSError:
        return False
