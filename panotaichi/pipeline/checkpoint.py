"""The run's checkpoint: core + lifter state and the trajectory so far, written atomically.

`RUN/checkpoint.pt` is replaced in one rename, so a crash mid-write leaves the previous one.
"""

from __future__ import annotations

from pathlib import Path

import torch

from panotaichi.atomic import replacing
from panotaichi.errors import InputError

NAME = "checkpoint.pt"
VERSION = 1


def save_checkpoint(run_dir: Path, core, lifter, rows: list, recording_id: str, skipped: int) -> Path:
    """rows: the trajectory so far, [(index, name, timestamp, pose (4,4))]."""
    path = Path(run_dir) / NAME
    data = {
        "version": VERSION,
        "core": core.state_dict(),
        "lifter": lifter.state_dict() if lifter is not None else None,
        "rows": [(int(i), str(n), float(t), torch.from_numpy(p.copy())) for i, n, t, p in rows],
        "recording_id": recording_id,
        "skipped": int(skipped),
    }
    with replacing(path) as tmp:
        torch.save(data, tmp)
    return path


def load_checkpoint(run_dir: Path) -> dict:
    path = Path(run_dir) / NAME
    if not path.is_file():
        raise InputError("no checkpoint to resume from", path)
    try:
        # weights_only=False: the file is one this program wrote into the run folder.
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputError(f"checkpoint does not load: {e}", path) from None
    if not isinstance(data, dict) or data.get("version") != VERSION:
        raise InputError(f"not a panotaichi checkpoint of version {VERSION}", path)
    data["rows"] = [(i, n, t, p.numpy().astype("float64")) for i, n, t, p in data["rows"]]
    return data
