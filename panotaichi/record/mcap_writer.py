"""An MCAP of a run with Foxglove protobuf schemas, for Foxglove Studio and `rerun mcap`.

Topics (frame ids: `world`, `camera`):

    /camera/color        foxglove.RawImage rgb8: the input colour
    /camera/depth        foxglove.RawImage 32FC1: the input depth in metres
    /camera/render       foxglove.RawImage rgb8: the map rendered at the estimated pose
    /camera/calibration  foxglove.CameraCalibration: the pinhole intrinsics, no distortion
    /camera/pose         foxglove.PoseInFrame: the estimated camera-to-world pose in `world`
    /tf                  foxglove.FrameTransform: world -> camera, the same pose

Message times are the frame's timestamp (seconds where the layout has them, else its number).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from panotaichi.geometry import rotmat_to_quat
from panotaichi.types import Intrinsics

TOPICS = ("/camera/color", "/camera/depth", "/camera/render", "/camera/calibration", "/camera/pose", "/tf")


class McapRecorder:
    def __init__(self, path: str | Path, intrinsics: Intrinsics):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self.K = intrinsics
        self._closed = False

    def write_frame(
        self,
        timestamp: float,
        color: np.ndarray,
        depth: np.ndarray,
        pose: np.ndarray,
        render_color: np.ndarray | None = None,
    ) -> None:
        """color (H,W,3) uint8, depth (H,W) float32 metres, pose (4,4) camera-to-world,
        render_color (H,W,3) float in [0,1] or None."""
        ns = int(round(float(timestamp) * 1e9))
        stamp = Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)
        w = self._writer
        H, W = depth.shape

        def raw(topic: str, img: np.ndarray, encoding: str) -> None:
            img = np.ascontiguousarray(img)
            w.write_message(
                topic,
                RawImage(
                    timestamp=stamp,
                    frame_id="camera",
                    width=W,
                    height=H,
                    encoding=encoding,
                    step=img.strides[0],
                    data=img.tobytes(),
                ),
                log_time=ns,
                publish_time=ns,
            )

        raw("/camera/color", color.astype(np.uint8), "rgb8")
        raw("/camera/depth", depth.astype(np.float32), "32FC1")
        if render_color is not None:
            raw("/camera/render", (np.clip(render_color, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8), "rgb8")
        K = self.K
        P = [K.fx, 0.0, K.cx, 0.0, 0.0, K.fy, K.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        w.write_message(
            "/camera/calibration",
            CameraCalibration(
                timestamp=stamp,
                frame_id="camera",
                width=K.width,
                height=K.height,
                distortion_model="plumb_bob",
                D=[0.0] * 5,
                K=K.K.reshape(-1).tolist(),
                R=np.eye(3).reshape(-1).tolist(),
                P=P,
            ),
            log_time=ns,
            publish_time=ns,
        )
        q = rotmat_to_quat(pose[:3, :3])
        t = pose[:3, 3]
        quat = Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
        vec = Vector3(x=t[0], y=t[1], z=t[2])
        w.write_message(
            "/camera/pose",
            PoseInFrame(timestamp=stamp, frame_id="world", pose=Pose(position=vec, orientation=quat)),
            log_time=ns,
            publish_time=ns,
        )
        w.write_message(
            "/tf",
            FrameTransform(
                timestamp=stamp, parent_frame_id="world", child_frame_id="camera", translation=vec, rotation=quat
            ),
            log_time=ns,
            publish_time=ns,
        )

    def close(self) -> None:
        """Write the summary and footer; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()
