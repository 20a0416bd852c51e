"""A small ROS 2 CDR deserialiser for the few message types the MCAP reader needs.

ROS 2 serialises messages as OMG CDR: a 4-byte encapsulation header (representation id, big
or little endian) then the fields in order, each aligned to its own size counted from the end
of the header. Classic CDR (XCDR1, ROS 2's default) aligns 8-byte values to 8; XCDR2 caps
alignment at 4. Strings are a uint32 length (NUL included) and the bytes; sequences are a
uint32 count and the elements; fixed arrays are the elements only. (mcap-ros2-support is not
installed on the development machines, so the reader decodes these types itself.)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

# Representation ids (first two header bytes): CDR_BE, CDR_LE, PL_CDR_BE, PL_CDR_LE are XCDR1;
# higher ids (CDR2_BE/LE, D_CDR2, PL_CDR2) are XCDR2.
_XCDR1_IDS = (0x0000, 0x0001, 0x0002, 0x0003)


class CdrError(ValueError):
    """The bytes do not hold the message type they were read as."""


class CdrReader:
    def __init__(self, data: bytes | memoryview):
        self.buf = memoryview(data)
        if len(self.buf) < 4:
            raise CdrError("shorter than the 4-byte CDR header")
        rep = (self.buf[0] << 8) | self.buf[1]
        self.endian = "<" if rep & 1 else ">"
        self.max_align = 8 if rep in _XCDR1_IDS else 4
        self.pos = 4

    def _align(self, size: int) -> None:
        a = min(size, self.max_align)
        self.pos += (-(self.pos - 4)) % a

    def _take(self, n: int) -> memoryview:
        if self.pos + n > len(self.buf):
            raise CdrError(f"message ends early (needs {self.pos + n} bytes, has {len(self.buf)})")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def _scalar(self, fmt: str, size: int):
        self._align(size)
        return struct.unpack(self.endian + fmt, self._take(size))[0]

    def uint8(self) -> int:
        return self._take(1)[0]

    def int32(self) -> int:
        return self._scalar("i", 4)

    def uint32(self) -> int:
        return self._scalar("I", 4)

    def string(self) -> str:
        n = self.uint32()
        raw = bytes(self._take(n))
        return raw[:-1].decode("utf-8", "replace") if n else ""

    def float64_array(self, n: int | None = None) -> np.ndarray:
        """A fixed array of n float64, or a sequence (count first) when n is None."""
        if n is None:
            n = self.uint32()
        if n == 0:
            return np.zeros(0)
        self._align(8)
        return np.frombuffer(self._take(8 * n), dtype=self.endian + "f8").astype(np.float64)

    def bytes_seq(self) -> memoryview:
        n = self.uint32()
        return self._take(n)


@dataclass
class RawImage:
    stamp_ns: int
    width: int
    height: int
    encoding: str
    step: int
    big_endian: bool
    data: memoryview | bytes


@dataclass
class CompressedImage:
    stamp_ns: int
    format: str
    data: memoryview | bytes


@dataclass
class Calibration:
    width: int
    height: int
    K: np.ndarray  # (3,3)


@dataclass
class Pose:
    stamp_ns: int
    position: np.ndarray  # (3,)
    orientation: np.ndarray  # (4,) qx qy qz qw


def _header(r: CdrReader) -> int:
    """std_msgs/Header -> stamp in nanoseconds (the frame_id string is read past)."""
    sec = r.int32()
    nsec = r.uint32()
    r.string()
    return sec * 1_000_000_000 + nsec


def _image(r: CdrReader) -> RawImage:
    stamp = _header(r)
    height, width = r.uint32(), r.uint32()
    encoding = r.string()
    big = bool(r.uint8())
    step = r.uint32()
    return RawImage(stamp, width, height, encoding, step, big, r.bytes_seq())


def _compressed(r: CdrReader) -> CompressedImage:
    stamp = _header(r)
    fmt = r.string()
    return CompressedImage(stamp, fmt, r.bytes_seq())


def _camera_info(r: CdrReader) -> Calibration:
    _header(r)
    height, width = r.uint32(), r.uint32()
    r.string()  # distortion_model
    r.float64_array()  # d (sequence)
    K = r.float64_array(9).reshape(3, 3)
    return Calibration(width, height, K)


def _pose_stamped(r: CdrReader) -> Pose:
    stamp = _header(r)
    return Pose(stamp, r.float64_array(3), r.float64_array(4))


def header_stamp(data: bytes | memoryview) -> int:
    """The header stamp (ns) of any message that starts with a std_msgs/Header, without decoding the rest."""
    r = CdrReader(data)
    sec = r.int32()
    return sec * 1_000_000_000 + r.uint32()


DECODERS = {
    "sensor_msgs/msg/Image": _image,
    "sensor_msgs/msg/CompressedImage": _compressed,
    "sensor_msgs/msg/CameraInfo": _camera_info,
    "geometry_msgs/msg/PoseStamped": _pose_stamped,
}


def decode(type_name: str, data: bytes | memoryview):
    """Decode a CDR message of one of DECODERS' types; CdrError when the bytes do not fit."""
    return DECODERS[type_name](CdrReader(data))
