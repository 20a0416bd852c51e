"""MCAP scenes written with the `mcap` package (Foxglove protobuf and ROS 2 CDR) and read back."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter

from panotaichi.config import ReaderConfig
from panotaichi.errors import InputError
from panotaichi.geometry import rotmat_to_quat
from panotaichi.io import cdr, detect_layout, open_scene
from tests.helpers.scene_files import K, make_frames, write_labels
from tests.helpers.scene_files import reprojection_error

T0 = 1_700_000_000  # seconds


def _stamp(i: int) -> int:
    return T0 * 1_000_000_000 + i * 33_333_333  # 30 Hz, in nanoseconds


# ------------------------------------------------------------------------------------------ Foxglove


def write_foxglove(path, frames, compressed=False):
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        calib = CameraCalibration(
            width=K.width, height=K.height, distortion_model="plumb_bob", K=list(K.K.ravel()), P=[0.0] * 12
        )
        calib.timestamp.FromNanoseconds(_stamp(0))
        w.write_message("/camera/calibration", calib, log_time=_stamp(0), publish_time=_stamp(0))
        for i, (color, depth, T) in enumerate(frames):
            ns = _stamp(i)
            if compressed:
                ok, png = cv2.imencode(".png", color[..., ::-1])
                img = CompressedImage(format="png", data=png.tobytes())
            else:
                img = RawImage(width=K.width, height=K.height, encoding="rgb8", step=3 * K.width, data=color.tobytes())
            img.timestamp.FromNanoseconds(ns)
            w.write_message("/camera/color", img, log_time=ns, publish_time=ns)
            mm = np.round(depth * 1000).astype("<u2")
            if compressed:  # a 16-bit PNG on a depth topic
                d = CompressedImage(format="png", data=cv2.imencode(".png", mm)[1].tobytes())
            else:
                d = RawImage(width=K.width, height=K.height, encoding="16UC1", step=2 * K.width, data=mm.tobytes())
            d.timestamp.FromNanoseconds(ns + 2_000_000)  # depth 2 ms after colour
            w.write_message("/camera/depth", d, log_time=ns + 2_000_000, publish_time=ns + 2_000_000)
            q = rotmat_to_quat(T[:3, :3])
            pose = PoseInFrame(frame_id="world")
            pose.timestamp.FromNanoseconds(ns)
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = T[:3, 3]
            o = pose.pose.orientation
            o.x, o.y, o.z, o.w = q
            w.write_message("/camera/pose", pose, log_time=ns, publish_time=ns)
    return path


@pytest.mark.parametrize("compressed", [False, True])
def test_foxglove_mcap_roundtrip(tmp_path, compressed):
    frames = make_frames(5)
    path = write_foxglove(tmp_path / "rec.mcap", frames, compressed)
    assert detect_layout(path) == "mcap" and detect_layout(tmp_path) == "mcap"
    scene = open_scene(path, ReaderConfig())
    assert scene.layout == "mcap" and len(scene) == 5 and scene.has_poses and scene.intrinsics == K
    assert scene.details == {
        "colour topic": "/camera/color",
        "depth topic": "/camera/depth",
        "camera topic": "/camera/calibration",
        "pose topic": "/camera/pose",
    }
    got = list(scene)
    for i, (f, (c, d, T)) in enumerate(zip(got, frames)):
        assert np.array_equal(f.color, c)
        assert np.allclose(f.depth, d, atol=6e-4)
        assert np.allclose(f.pose_gt, T, atol=1e-9)
        assert f.timestamp == pytest.approx(_stamp(i) * 1e-9) and f.name == f"frame{i:06d}"
    assert reprojection_error(got[0], got[-1]) < 0.005


def test_mcap_labels_and_options(tmp_path):
    write_foxglove(tmp_path / "rec.mcap", make_frames(6))
    write_labels(tmp_path, [f"frame{i:06d}" for i in range(6)])
    scene = open_scene(tmp_path, ReaderConfig(start=1, stride=2, size="16x12"))
    assert len(scene) == 3 and scene.has_gt_labels
    f = scene.frame(1)
    assert f.frame_id == 3 and f.color.shape == (12, 16, 3) and f.gt_labels.ids.shape == (12, 16)
    assert f.timestamp == pytest.approx(_stamp(3) * 1e-9)
    scene.close()


# ------------------------------------------------------------------------------------------ ROS 2


class CdrWriter:
    """Little-endian XCDR1, as ROS 2 writes it (test side, so the decoder is checked on bytes
    laid out by separate code)."""

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _pad(self, n):
        self.buf += b"\x00" * ((-(len(self.buf) - 4)) % n)

    def put(self, fmt, *vals):
        self._pad(struct.calcsize(fmt[-1]))
        self.buf += struct.pack("<" + fmt, *vals)

    def string(self, s):
        b = s.encode() + b"\x00"
        self.put("I", len(b))
        self.buf += b

    def blob(self, b):
        self.put("I", len(b))
        self.buf += b

    def header(self, ns, frame="camera"):
        self.put("i", ns // 1_000_000_000)
        self.put("I", ns % 1_000_000_000)
        self.string(frame)


def ros_image(ns, arr, encoding):
    w = CdrWriter()
    w.header(ns)
    w.put("I", arr.shape[0])
    w.put("I", arr.shape[1])
    w.string(encoding)
    w.put("B", 0)
    w.put("I", arr.strides[0])
    w.blob(arr.tobytes())
    return bytes(w.buf)


def ros_compressed(ns, fmt, data):
    w = CdrWriter()
    w.header(ns)
    w.string(fmt)
    w.blob(data)
    return bytes(w.buf)


def ros_camera_info(ns):
    w = CdrWriter()
    w.header(ns)
    w.put("I", K.height)
    w.put("I", K.width)
    w.string("plumb_bob")
    w.put("I", 5)
    w.put("5d", *[0.0] * 5)
    w.put("9d", *K.K.ravel())
    w.put("9d", *np.eye(3).ravel())
    w.put("12d", *[0.0] * 12)
    w.put("I", 0)
    w.put("I", 0)
    for _ in range(4):
        w.put("I", 0)
    w.put("B", 0)
    return bytes(w.buf)


def ros_pose(ns, T):
    w = CdrWriter()
    w.header(ns, "world")
    w.put("3d", *T[:3, 3])
    w.put("4d", *rotmat_to_quat(T[:3, :3]))
    return bytes(w.buf)


def write_ros2(path, frames, depth_kind="32FC1", corrupt_frame=None):
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros2")
        ch = {}
        depth_schema = (
            "sensor_msgs/msg/CompressedImage" if depth_kind.startswith("compressed") else "sensor_msgs/msg/Image"
        )
        for topic, schema in [
            ("/cam/color/compressed", "sensor_msgs/msg/CompressedImage"),
            ("/cam/depth", depth_schema),
            ("/cam/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("/gt/pose", "geometry_msgs/msg/PoseStamped"),
        ]:
            sid = w.register_schema(name=schema, encoding="ros2msg", data=b"# definition not needed to decode")
            ch[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)

        def add(topic, ns, data):
            w.add_message(channel_id=ch[topic], log_time=ns, publish_time=ns, data=data)

        add("/cam/camera_info", _stamp(0), ros_camera_info(_stamp(0)))
        for i, (color, depth, T) in enumerate(frames):
            ns = _stamp(i)
            ok, jpg = cv2.imencode(".jpg", color[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
            add("/cam/color/compressed", ns, ros_compressed(ns, "jpeg", jpg.tobytes()))
            if depth_kind == "32FC1":
                dmsg = ros_image(ns, depth.astype("<f4"), "32FC1")
            elif depth_kind == "compressedDepth":
                # compressed_depth_image_transport: 12-byte config header, then a 16-bit PNG of mm
                png = cv2.imencode(".png", np.round(depth * 1000).astype(np.uint16))[1].tobytes()
                dmsg = ros_compressed(ns, "16UC1; compressedDepth png", struct.pack("<iff", 0, 0, 0) + png)
            elif depth_kind == "compressedDepth32":
                # 32FC1: the PNG holds quantised inverse depth q = a / depth + b
                a, b = 30000.0, 5.0
                png = cv2.imencode(".png", np.round(a / depth + b).astype(np.uint16))[1].tobytes()
                dmsg = ros_compressed(ns, "32FC1; compressedDepth png", struct.pack("<iff", 0, a, b) + png)
            else:
                dmsg = ros_image(ns, np.round(depth * 1000).astype("<u2"), "16UC1")
            if i == corrupt_frame:
                dmsg = dmsg[:60]  # cut inside the pixel data
            add("/cam/depth", ns, dmsg)
            add("/gt/pose", ns, ros_pose(ns, T))
        w.finish()
    return path


@pytest.mark.parametrize(
    "depth_kind,depth_tol", [("32FC1", 1e-6), ("16UC1", 6e-4), ("compressedDepth", 6e-4), ("compressedDepth32", 2e-4)]
)
def test_ros2_mcap_roundtrip(tmp_path, depth_kind, depth_tol):
    frames = make_frames(4)
    scene = open_scene(write_ros2(tmp_path / "ros.mcap", frames, depth_kind))
    assert len(scene) == 4 and scene.intrinsics == K and scene.has_poses
    got = list(scene)
    for f, (c, d, T) in zip(got, frames):
        ok, jpg = cv2.imencode(".jpg", c[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        assert np.array_equal(f.color, cv2.imdecode(jpg, cv2.IMREAD_COLOR)[..., ::-1])  # the same JPEG, decoded
        assert np.allclose(f.depth, d, atol=depth_tol)  # each encoding's quantisation
        assert np.allclose(f.pose_gt, T, atol=1e-9)
    assert reprojection_error(got[0], got[-1]) < 0.005


def test_ros2_corrupt_message_is_named_and_skippable(tmp_path):
    path = write_ros2(tmp_path / "ros.mcap", make_frames(4), corrupt_frame=2)
    scene = open_scene(path)
    with pytest.raises(InputError, match=r"ros.mcap: frame000002: message ends early"):
        scene.frame(2)
    skipping = open_scene(path, ReaderConfig(skip_bad_frames=True))
    assert [f.frame_id for f in skipping] == [0, 1, 3] and skipping.skipped == 1


def test_cdr_pose_stamped_bytes_laid_out_by_hand():
    # XCDR1 little endian: header; sec @0, nanosec @4, frame_id length @8 ("map\0" @12..15);
    # the first float64 is aligned to 8 -> @16 (no padding needed); 7 doubles follow.
    body = struct.pack("<iII4s", 12, 500, 4, b"map\x00") + struct.pack("<7d", 1, 2, 3, 0, 0, 0, 1)
    msg = cdr.decode("geometry_msgs/msg/PoseStamped", b"\x00\x01\x00\x00" + body)
    assert msg.stamp_ns == 12_000_000_500 and list(msg.position) == [1, 2, 3] and list(msg.orientation) == [0, 0, 0, 1]
    # frame_id "odom" (5 bytes with NUL) ends at 17: padding to 24 before the doubles.
    body = struct.pack("<iII5s7x", 1, 0, 5, b"odom\x00") + struct.pack("<7d", 4, 5, 6, 0, 0, 1, 0)
    msg = cdr.decode("geometry_msgs/msg/PoseStamped", b"\x00\x01\x00\x00" + body)
    assert list(msg.position) == [4, 5, 6] and list(msg.orientation) == [0, 0, 1, 0]
    # Big endian (CDR_BE), and XCDR2 where doubles are aligned to 4 only (17 -> 20).
    body = struct.pack(">iII5s7x", 1, 0, 5, b"odom\x00") + struct.pack(">7d", 4, 5, 6, 0, 0, 1, 0)
    assert list(cdr.decode("geometry_msgs/msg/PoseStamped", b"\x00\x00\x00\x00" + body).position) == [4, 5, 6]
    body = struct.pack("<iII5s3x", 1, 0, 5, b"odom\x00") + struct.pack("<7d", 4, 5, 6, 0, 0, 1, 0)
    assert list(cdr.decode("geometry_msgs/msg/PoseStamped", b"\x00\x07\x00\x00" + body).position) == [4, 5, 6]
    with pytest.raises(cdr.CdrError, match="ends early"):
        cdr.decode("geometry_msgs/msg/PoseStamped", b"\x00\x01\x00\x00" + body[:30])


def test_mcap_without_depth_or_not_mcap(tmp_path):
    path = tmp_path / "color_only.mcap"
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        img = RawImage(width=2, height=2, encoding="rgb8", step=6, data=bytes(12))
        w.write_message("/camera/color", img, log_time=1, publish_time=1)
    with pytest.raises(
        InputError,
        match=r"color_only.mcap: needs a colour and a depth image topic.*"
        r"/camera/color \(foxglove.RawImage\)",
    ):
        open_scene(path)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(InputError, match="junk.mcap: not a readable MCAP"):
        open_scene(junk)
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(b"\x89MCAP0\r\n")  # the magic alone: too short to hold a footer
    with pytest.raises(InputError, match="header.mcap: not a readable MCAP"):
        open_scene(header_only)
