"""MCAP recordings: ROS 2 (CDR) and Foxglove (protobuf) image, depth, calibration and pose topics.

Opening scans the file once (decoding messages but keeping only their times), picks the colour
topic, the depth topic (raw 16UC1 millimetres / 32FC1 metres, or compressed 16-bit PNG and ROS
compressedDepth), a calibration topic of the depth's size and an optional pose topic
(`geometry_msgs/msg/PoseStamped` or `foxglove.PoseInFrame`, taken as the camera-to-world pose
of the camera's optical frame). Each colour message is a frame; its depth and pose are the
messages nearest in header time within MCAP_MAX_DT (frames without one are left out, as for
TUM). Frames are read back by log time through the file's chunk index, so memory stays flat.
Frames are named frame%06d by their position, which is also how label PNGs beside the file
are named.
"""

from __future__ import annotations

import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from google.protobuf.message import DecodeError
from mcap_protobuf.decoder import DecoderFactory

from panotaichi.errors import InputError
from panotaichi.geometry import make_pose, quat_to_rotmat
from panotaichi.io.cdr import Calibration, CdrError, CompressedImage, Pose, RawImage, decode, header_stamp
from panotaichi.io.images import ground_truth_pose, resize_color
from panotaichi.io.layouts import Entry, Source, nearest_index
from panotaichi.types import Intrinsics

MCAP_MAX_DT = 0.02  # seconds between a colour frame and its depth / pose
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
IMAGE_TYPES = (
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "foxglove.RawImage",
    "foxglove.CompressedImage",
)
CALIB_TYPES = ("sensor_msgs/msg/CameraInfo", "foxglove.CameraCalibration")
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "foxglove.PoseInFrame")


def _stamp_ns(ts) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _from_protobuf(name: str, m):
    """A Foxglove protobuf message -> the same plain records the CDR decoder gives."""
    if name == "foxglove.RawImage":
        return RawImage(_stamp_ns(m.timestamp), m.width, m.height, m.encoding, m.step, False, m.data)
    if name == "foxglove.CompressedImage":
        return CompressedImage(_stamp_ns(m.timestamp), m.format, m.data)
    if name == "foxglove.CameraCalibration":
        return Calibration(m.width, m.height, np.array(m.K, dtype=np.float64).reshape(3, 3))
    assert name == "foxglove.PoseInFrame", name  # the scan passes only the types above
    p, q = m.pose.position, m.pose.orientation
    return Pose(_stamp_ns(m.timestamp), np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def _is_depth(topic: str, msg) -> bool:
    if isinstance(msg, RawImage):
        return msg.encoding in DEPTH_ENCODINGS
    fmt = msg.format.lower()
    return "compresseddepth" in fmt or "16uc1" in fmt or "32fc1" in fmt or "depth" in topic.lower()


def _raw_array(msg: RawImage, channels: int, dtype: str, where: str) -> np.ndarray:
    """(H,W[,C]) view of a raw image's rows, honouring its step (row padding) and byte order."""
    item = np.dtype(dtype).itemsize
    row = msg.width * channels * item
    if msg.step < row or len(msg.data) < msg.step * msg.height:
        raise ValueError(
            f"{where}: {len(msg.data)} bytes do not hold {msg.width}x{msg.height} {msg.encoding} with step {msg.step}"
        )
    buf = np.frombuffer(msg.data, dtype=np.uint8, count=msg.step * msg.height).reshape(msg.height, msg.step)
    arr = buf[:, :row].copy().view((">" if msg.big_endian else "<") + dtype)
    return arr.reshape(msg.height, msg.width, channels) if channels > 1 else arr


def decode_color_msg(msg, where: str) -> np.ndarray:
    """(H,W,3) uint8 RGB from a raw or compressed image message."""
    if isinstance(msg, CompressedImage):
        bgr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{where}: compressed colour ({msg.format}) does not decode")
        return np.ascontiguousarray(bgr[..., ::-1])
    enc = msg.encoding
    if enc in ("rgb8", "bgr8", "8UC3"):
        rgb = _raw_array(msg, 3, "u1", where)
        return rgb if enc == "rgb8" else np.ascontiguousarray(rgb[..., ::-1])
    if enc in ("rgba8", "bgra8"):
        rgba = _raw_array(msg, 4, "u1", where)
        return np.ascontiguousarray(rgba[..., :3] if enc == "rgba8" else rgba[..., 2::-1])
    if enc in ("mono8", "8UC1"):
        return np.repeat(_raw_array(msg, 1, "u1", where)[..., None], 3, axis=2)
    raise ValueError(f"{where}: colour encoding {enc!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")


def decode_depth_msg(msg, where: str) -> np.ndarray:
    """(H,W) float32 metres, 0 = invalid, from a raw or compressed depth message."""
    if isinstance(msg, RawImage):
        if msg.encoding == "32FC1":
            depth = _raw_array(msg, 1, "f4", where).astype(np.float32)
        elif msg.encoding in ("16UC1", "mono16"):
            depth = _raw_array(msg, 1, "u2", where).astype(np.float32) / np.float32(1000.0)
        else:
            raise ValueError(f"{where}: depth encoding {msg.encoding!r} is not 16UC1 or 32FC1")
    else:
        data = bytes(msg.data)
        quant = None
        if "compresseddepth" in msg.format.lower():
            # compressed_depth_image_transport: a 12-byte header (int32 format, float32 quantisation
            # a, b) before the PNG; 32FC1 PNGs hold quantised inverse depth a / (v - b).
            _, qa, qb = struct.unpack("<iff", data[:12])
            data, quant = data[12:], (qa, qb)
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            raise ValueError(f"{where}: compressed depth does not decode as a single-channel 16-bit PNG")
        if quant is not None and "32fc1" in msg.format.lower():
            v = raw.astype(np.float32)
            with np.errstate(divide="ignore"):
                depth = np.where(raw > 0, quant[0] / (v - quant[1]), 0.0).astype(np.float32)
        else:
            depth = raw.astype(np.float32) / np.float32(1000.0)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


@dataclass
class _Topic:
    type_name: str
    times: list[tuple[float, int]] = field(default_factory=list)  # (header time s, log time ns)
    first: object = None  # the first decoded message, for the calibration and classification


class McapSource(Source):
    layout = "mcap"

    def __init__(self, path: Path):
        self.path = path
        self.root = path.parent
        self._pb_factory = DecoderFactory()
        self._pb: dict[int, object] = {}  # schema id -> protobuf decoder
        self._lock = threading.Lock()  # one file handle, used from the prefetch and caller threads
        self._file = open(path, "rb")
        try:
            self._reader = make_reader(self._file)
            topics, poses = self._scan()
        except (McapError, EOFError, struct.error, CdrError, ValueError, OSError) as e:
            # OSError: a seek before the start, in a file too short to hold a footer
            self._file.close()
            raise InputError(f"not a readable MCAP ({type(e).__name__}: {e})", path) from None
        except BaseException:
            self._file.close()
            raise
        try:
            self._setup(topics, poses)
        except BaseException:
            self._file.close()
            raise

    def _decode(self, schema, channel, message):
        name = schema.name if schema is not None else ""
        if channel.message_encoding == "cdr":
            return decode(name, message.data)
        if channel.message_encoding == "protobuf":
            return _from_protobuf(name, self._protobuf(schema)(message.data))
        return None

    def _protobuf(self, schema):
        if schema.id not in self._pb:
            self._pb[schema.id] = self._pb_factory.decoder_for("protobuf", schema)
        return self._pb[schema.id]

    def _scan(self):
        """Topics of the supported types with every message's (header time, log time), and all poses.

        Image messages are decoded in full only for the first of each topic (to tell colour from
        depth); the others only for their time, so that one corrupt message fails its own frame
        (skippable) and not the whole file.
        """
        wanted = IMAGE_TYPES + CALIB_TYPES + POSE_TYPES
        topics: dict[str, _Topic] = {}
        poses: list[tuple[float, tuple[str, Pose | Exception]]] = []
        for schema, channel, message in self._reader.iter_messages(log_time_order=True):
            name = schema.name if schema is not None else ""
            if name not in wanted or channel.message_encoding not in ("cdr", "protobuf"):
                continue
            t = channel.topic
            if t not in topics:
                try:
                    topics[t] = _Topic(name, first=self._decode(schema, channel, message))
                except Exception as e:  # CdrError, protobuf's DecodeError, ...
                    raise InputError(f"first message on {t} ({name}) does not decode: {e}", self.path) from None
            if name in CALIB_TYPES:
                continue
            stamp = self._stamp(schema, channel, message)
            if name in POSE_TYPES:
                try:
                    pose = self._decode(schema, channel, message)
                except Exception as e:  # reported by the frame that needs this pose
                    pose = e
                poses.append((stamp * 1e-9, (t, pose)))
            else:
                topics[t].times.append((stamp * 1e-9, message.log_time))
        return topics, poses

    def _stamp(self, schema, channel, message) -> int:
        """Header time in ns; the log time when the header is unset or does not decode."""
        try:
            if channel.message_encoding == "cdr":
                stamp = header_stamp(message.data)
            else:
                stamp = _stamp_ns(self._protobuf(schema)(message.data).timestamp)
        except Exception:  # the frame's own load reports what is wrong with it
            stamp = 0
        return stamp if stamp > 0 else message.log_time

    def _setup(self, topics: dict[str, _Topic], poses) -> None:
        path = self.path
        images = {t: v for t, v in sorted(topics.items()) if v.type_name in IMAGE_TYPES}
        depth_topics = [t for t, v in images.items() if _is_depth(t, v.first)]
        color_topics = [t for t in images if t not in depth_topics]
        if not color_topics or not depth_topics:
            found = ", ".join(f"{t} ({v.type_name})" for t, v in sorted(topics.items())) or "none"
            raise InputError(
                f"needs a colour and a depth image topic ({', '.join(IMAGE_TYPES)}); supported topics found: {found}",
                path,
            )
        self.color_topic, self.depth_topic = color_topics[0], depth_topics[0]
        d0 = decode_depth_msg(
            self._fetch(self.depth_topic, images[self.depth_topic].times[0][1]), f"{path}:{self.depth_topic}"
        )
        h, w = d0.shape
        calibs = [v.first for v in topics.values() if v.type_name in CALIB_TYPES]
        match = [c for c in calibs if (c.width, c.height) == (w, h)]
        if not match:
            sizes = ", ".join(f"{c.width}x{c.height}" for c in calibs) or "none"
            raise InputError(f"no CameraInfo / CameraCalibration of the depth size {w}x{h} (found: {sizes})", path)
        K = match[0].K
        self.intrinsics = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), w, h)
        calib_topic = next(t for t, v in topics.items() if v.first is match[0])
        self.has_poses = bool(poses)
        self.pose_topic = poses[0][1][0] if poses else None
        pose_list = sorted(((t, m) for t, (topic, m) in poses if topic == self.pose_topic), key=lambda x: x[0])
        pose_t = [t for t, _ in pose_list]
        depth_times = sorted(images[self.depth_topic].times)
        depth_t = [t for t, _ in depth_times]
        self.entries = []
        for t, log_time in sorted(images[self.color_topic].times):
            j = nearest_index(depth_t, t)
            if abs(depth_t[j] - t) > MCAP_MAX_DT:
                continue
            pose = None
            if pose_list:
                k = nearest_index(pose_t, t)
                if abs(pose_t[k] - t) > MCAP_MAX_DT:
                    continue
                pose = pose_list[k][1]
            n = len(self.entries)
            self.entries.append(Entry(n, t, f"frame{n:06d}", log_time, depth_times[j][1], pose))
        self.details = {
            "colour topic": self.color_topic,
            "depth topic": self.depth_topic,
            "camera topic": calib_topic,
            "pose topic": self.pose_topic or "none",
        }
        if not self.entries:
            raise InputError(
                f"no {self.color_topic} frame has a {self.depth_topic} frame"
                f"{' and a pose' if pose_list else ''} within {MCAP_MAX_DT} s",
                path,
            )

    def _fetch(self, topic: str, log_time: int):
        with self._lock:
            for schema, channel, message in self._reader.iter_messages(
                topics=[topic], starting_at=log_time, ending_at=log_time
            ):
                return self._decode(schema, channel, message)
        raise InputError(f"{topic}: message at log time {log_time} vanished", self.path)

    def load(self, e: Entry):
        try:
            cmsg = self._fetch(self.color_topic, e.color)
            color = decode_color_msg(cmsg, f"{self.color_topic} at {e.timestamp:.6f}")
            depth = decode_depth_msg(self._fetch(self.depth_topic, e.depth), f"{self.depth_topic} at {e.timestamp:.6f}")
        except (McapError, DecodeError, CdrError, ValueError, struct.error) as err:
            raise InputError(f"{e.name}: {err}", self.path) from None
        if depth.shape != (self.intrinsics.height, self.intrinsics.width):
            raise InputError(
                f"{e.name}: depth is {depth.shape[1]}x{depth.shape[0]}, the camera "
                f"{self.intrinsics.width}x{self.intrinsics.height}",
                self.path,
            )
        # A colour camera larger than the depth (as on ScanNet) is resized to the depth's size.
        color = resize_color(color, depth.shape[1], depth.shape[0])
        return color, depth, self.pose(e)

    def pose(self, e: Entry) -> np.ndarray | None:
        if isinstance(e.pose, Exception):
            raise InputError(f"{e.name}: pose message on {self.pose_topic} does not decode: {e.pose}", self.path)
        if e.pose is None or not np.all(np.isfinite(e.pose.orientation)):
            return None
        T = make_pose(quat_to_rotmat(e.pose.orientation), e.pose.position)
        return ground_truth_pose(T, self.path, f"{e.name}: pose on {self.pose_topic}")

    def close(self) -> None:
        self._file.close()
