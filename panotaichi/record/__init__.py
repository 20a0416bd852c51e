"""Recordings of a run: the Rerun .rrd (with its default blueprint) and the Foxglove MCAP."""

from panotaichi.record.mcap_writer import McapRecorder
from panotaichi.record.rerun_recorder import FrameLog, RerunRecorder

__all__ = ["FrameLog", "McapRecorder", "RerunRecorder"]
