"""RGB-D Gaussian SLAM core: tracking, densification, keyframes, mapping, pruning (paper Sec. 3.1-3.2)."""

from panotaichi.slam.core import MapResult, SlamCore
from panotaichi.slam.tracking import TrackResult

__all__ = ["MapResult", "SlamCore", "TrackResult"]
