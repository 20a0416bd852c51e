"""Read a run's .rrd back (rerun's RrdReader): which frames each entity has, and the poses logged.

For tests and tools that check a recording; the viewer is what people use.
"""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

from panotaichi.record.rerun_recorder import CAM


class RrdContents:
    """rows[entity][component] -> {frame index: [values logged at that frame, in order]}, values as
    Python lists; static rows and rows without a frame time (logged off the recording thread)
    under frame None."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.rows: dict[str, dict[str, dict[int | None, list]]] = defaultdict(
            lambda: defaultdict(lambda: defaultdict(list))
        )
        reader = RrdReader(self.path)
        self.blueprints = len(reader.blueprints())  # the default layout travels in the file
        for chunk in reader.stream():
            batch = chunk.to_record_batch()
            entity = chunk.entity_path.lstrip("/")
            frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else None
            for name in batch.schema.names:
                if ":" not in name:  # row ids and time columns
                    continue
                values = batch.column(name).to_pylist()
                for i, v in enumerate(values):
                    if v is not None:
                        self.rows[entity][name][None if frames is None else frames[i]].append(v)

    def texts(self, entity: str = "events") -> list[str]:
        """Every TextLog line logged at `entity`."""
        return [t for vs in self.rows.get(entity, {}).get("TextLog:text", {}).values() for v in vs for t in v]

    def frames(self, entity: str, component: str) -> set[int]:
        return {k for k in self.rows.get(entity, {}).get(component, {}) if k is not None}

    def poses(self) -> dict[int, np.ndarray]:
        """frame -> (4,4) camera-to-world logged at world/camera (Rerun stores mat3x3 column-major)."""
        rows = self.rows.get(CAM, {})
        out = {}
        for k, t in rows.get("Transform3D:translation", {}).items():
            T = np.eye(4)
            T[:3, :3] = np.asarray(rows["Transform3D:mat3x3"][k][-1][0], dtype=np.float64).reshape(3, 3).T
            T[:3, 3] = t[-1][0]
            out[k] = T
        return out

    def last_strip(self, entity: str) -> np.ndarray:
        """(N,3) points of the latest line strip logged at `entity` (a trajectory so far)."""
        rows = self.rows.get(entity, {}).get("LineStrips3D:strips", {})
        last = max(k for k in rows if k is not None)
        return np.asarray(rows[last][-1][0], dtype=np.float64)


def rerun_cli() -> list[str]:
    """The `rerun` command of the running environment (the CLI that ships with rerun-sdk)."""
    exe = Path(sys.executable).with_name("rerun")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "rerun"]


def has_footer(path: str | Path) -> bool:
    """Whether the .rrd was finished (its footer written), i.e. not cut short."""
    import rerun_bindings

    try:
        return bool(rerun_bindings.check_for_rrd_footer(str(path)))
    except Exception:  # unreadable or not an .rrd at all: not a finished recording
        return False


def verify_rrd(path: str | Path) -> tuple[bool, str]:
    """`rerun rrd verify PATH`: (ok, output)."""
    p = subprocess.run([*rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    return p.returncode == 0, (p.stdout + p.stderr).strip()
