"""RUN/scene.json: which scene a run was made on, so a resume or an evaluation on another is caught.

The record is `Scene.identity()` (content, not path: a copy of the scene matches) plus the path
and the label set the map learns, written when a run starts.
"""

from __future__ import annotations

import json
from pathlib import Path

from panotaichi.errors import UserError

NAME = "scene.json"


def scene_record(scene, scene_dir, categories: dict | None) -> dict:
    names = None if categories is None else [c.name for c in categories.values()]
    return {**scene.identity(), "path": str(Path(scene_dir).resolve()), "categories": names}


def read_record(run_dir: Path) -> dict | None:
    try:
        return json.loads((Path(run_dir) / NAME).read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a run from before scene.json, or one that lost it: nothing to compare


def write_record(run_dir: Path, record: dict) -> None:
    (Path(run_dir) / NAME).write_text(json.dumps(record, indent=2) + "\n")


def mismatch(old: dict | None, new: dict, keys=None) -> str | None:
    """A one-line description of how `new` differs from the recorded scene, or None."""
    if old is None:
        return None
    keys = keys or [k for k in new if k not in ("path", "categories")]
    diff = [k for k in keys if old.get(k) != new.get(k)]
    if not diff:
        return None
    return (
        f"made on {old.get('path')} ({old.get('layout')}, {old.get('frames')} frames), which differs from "
        f"{new.get('path')} in {', '.join(diff)}"
    )


def check_resume(run_dir: Path, new: dict) -> None:
    """UserError when `--resume RUN` is given another scene or another label set than the run's."""
    old = read_record(run_dir)
    why = mismatch(old, new) or mismatch(old, new, ["categories"])
    if why:
        raise UserError(f"--resume: this run was {why}; resume it with its own scene", run_dir)
