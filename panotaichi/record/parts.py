"""A resumed run's recording in parts: each earlier invocation's file, cut back to the frames its
checkpoint kept, waits as `recording.partK.rrd` and is merged into `recording.rrd` at the end.

A run killed after its last checkpoint logged frames that its resumption does again; the
part keeps only the frames before the resume point, so the merged recording has each frame once.
Rows with no frame time (static camera and label set, recording properties) are kept.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import pyarrow.compute as pc
import rerun as rr
from rerun.chunk import Chunk, RrdReader

from panotaichi.record.readback import rerun_cli
from panotaichi.record.rerun_recorder import APP_ID

RRD = "recording.rrd"
FRAME = "frame"  # the recorder's sequence timeline


def _readable_copy(src: Path, dst: Path) -> None:
    """What of `src` decodes, as a finished .rrd (a killed writer leaves a cut last message)."""
    p = subprocess.run(
        [*rerun_cli(), "rrd", "filter", "--continue-on-error", str(src), "-o", str(dst)], capture_output=True, text=True
    )
    if p.returncode != 0 or not dst.is_file():
        raise OSError(f"{src}: could not be read back ({p.stderr.strip()[-200:]})")


def _before(chunk: Chunk, frame: int) -> Chunk | None:
    """The rows of `chunk` logged at frames < `frame`; the chunk itself when it has no frame time."""
    if FRAME not in chunk.timeline_names:
        return chunk
    batch = chunk.to_record_batch()
    keep = pc.less(batch.column(FRAME), frame)
    if pc.all(keep).as_py():
        return chunk
    kept = batch.filter(keep)
    return Chunk.from_record_batch(kept)[0] if kept.num_rows else None


def keep_frames_before(src: Path, dst: Path, frame: int, recording_id: str) -> None:
    """Write to `dst` the recording `src` without anything logged at frame >= `frame`."""
    with tempfile.TemporaryDirectory(dir=dst.parent) as tmp:
        readable = Path(tmp) / "readable.rrd"
        _readable_copy(src, readable)
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        out = Path(tmp) / "kept.rrd"
        rec.save(str(out))
        for chunk in RrdReader(readable).stream():
            kept = _before(chunk, frame)
            if kept is not None:
                rr.send_chunks(kept, recording=rec)
        rec.flush()
        rec.disconnect()
        os.replace(out, dst)


def set_aside(run_dir: Path, resume_at: int, recording_id: str) -> None:
    """Move the previous invocation's recording.rrd to the next recording.partK.rrd, keeping only the
    frames before `resume_at` (those the checkpoint holds)."""
    current = run_dir / RRD
    if not current.exists():
        return
    part = run_dir / f"recording.part{len(list(run_dir.glob('recording.part*.rrd')))}.rrd"
    keep_frames_before(current, part, resume_at, recording_id)
    current.unlink()


def merge_parts(run_dir: Path) -> str | None:
    """Fold recording.partK.rrd into recording.rrd; a warning to show when that fails."""
    parts = sorted(run_dir.glob("recording.part*.rrd"))
    if not parts:
        return None
    merged = run_dir / "recording.merged.rrd"
    p = subprocess.run(
        [*rerun_cli(), "rrd", "merge", *map(str, parts), str(run_dir / RRD), "-o", str(merged)],
        capture_output=True,
        text=True,
    )
    if p.returncode != 0 or not merged.is_file():
        return (
            f"could not merge the resumed recording parts ({p.stderr.strip()[-200:]}); "
            f"open them together: rerun {run_dir}/recording*.rrd"
        )
    os.replace(merged, run_dir / RRD)
    for part in parts:
        part.unlink()
    return None
