"""Every bad input a user can hand the readers gets one InputError naming the file and the fault."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from panotaichi.errors import InputError
from panotaichi.io import open_scene
from panotaichi.io.labels import encode_ids
from tests.helpers.scene_files import make_frames, write_labels, write_replica, write_7scenes


@pytest.fixture
def seven(tmp_path):
    return write_7scenes(tmp_path / "seven", make_frames(4))


@pytest.fixture
def replica(tmp_path):
    return write_replica(tmp_path / "rep", make_frames(4))


def _frame_error(root, i=2):
    scene = open_scene(root)
    with pytest.raises(InputError) as e:
        scene.frame(i)
    return str(e.value)


def test_folder_matching_no_layout(tmp_path):
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("hi")
    with pytest.raises(InputError) as e:
        open_scene(tmp_path / "stuff")
    msg = str(e.value)
    assert msg.startswith(f"{tmp_path / 'stuff'}: no known scene layout; looked for")
    for sign in (
        "results/frame%06d.jpg",
        "rgb.txt and depth.txt",
        "frame-%06d.color.jpg",
        "color/ and depth/",
        ".mcap",
    ):
        assert sign in msg
    with pytest.raises(InputError, match="scene not found"):
        open_scene(tmp_path / "nowhere")


def test_missing_image(seven):
    (seven / "frame-000002.depth.png").unlink()
    assert _frame_error(seven) == f"{seven / 'frame-000002.depth.png'}: image not found"


def test_corrupt_image(replica):
    (replica / "results" / "frame000002.jpg").write_bytes(b"\x00" * 100)
    assert _frame_error(replica) == f"{replica / 'results' / 'frame000002.jpg'}: colour image does not decode"


def test_truncated_jpeg(replica):
    path = replica / "results" / "frame000002.jpg"
    path.write_bytes(path.read_bytes()[:-200])
    assert _frame_error(replica) == f"{path}: truncated JPEG (no end-of-image marker)"


def test_depth_not_16bit(seven):
    path = seven / "frame-000002.depth.png"
    cv2.imwrite(str(path), np.zeros((24, 32, 3), np.uint8))
    assert "frame-000002.depth.png: depth must be a single-channel 16-bit PNG" in _frame_error(seven)


def test_depth_of_wrong_size(seven):
    path = seven / "frame-000002.depth.png"
    cv2.imwrite(str(path), np.ones((12, 16), np.uint16))
    assert _frame_error(seven) == f"{path}: depth is 16x12 but the colour image is 32x24"


def test_colour_of_wrong_size(seven):
    path = seven / "frame-000002.color.png"
    cv2.imwrite(str(path), np.zeros((12, 16, 3), np.uint8))
    assert _frame_error(seven) == f"{path}: image is 16x12 but the scene's camera is 32x24"


def _set_traj_value(replica, line: int, value: str, at: int = 3) -> None:
    lines = (replica / "traj.txt").read_text().splitlines()
    tokens = lines[line].split()
    lines[line] = " ".join(tokens[:at] + [value] + tokens[at + 1 :])
    (replica / "traj.txt").write_text("\n".join(lines) + "\n")


def test_pose_with_nan_or_inf_drops_only_the_ground_truth(seven, replica):
    """A lost pose (ScanNet writes -inf) leaves a usable RGB-D frame with no ground truth."""
    path = seven / "frame-000002.pose.txt"
    T = np.loadtxt(path)
    T[0, 3] = np.nan
    np.savetxt(path, T)
    _set_traj_value(replica, 2, "-inf")
    for root in (seven, replica):
        scene = open_scene(root)
        frame = scene.frame(2)
        assert frame.pose_gt is None and frame.depth.any() and scene.frame(1).pose_gt is not None
        assert scene.check_poses() == (1, 0)


def test_broken_pose_is_found_without_decoding_the_frames(replica):
    """check_poses reads every pose (`info` and `stream` call it), not just sampled frames."""
    _set_traj_value(replica, 3, "7.0", at=0)  # R[0, 0]: no longer orthonormal
    scene = open_scene(replica)
    with pytest.raises(InputError, match="line 4: pose is not a rigid transform"):
        scene.check_poses()
    from panotaichi.config import ReaderConfig

    assert open_scene(replica, ReaderConfig(skip_bad_frames=True)).check_poses() == (0, 1)


def test_pose_not_rigid(seven):
    path = seven / "frame-000001.pose.txt"
    np.savetxt(path, np.diag([2.0, 1, 1, 1]))
    assert "frame-000001.pose.txt: pose is not a rigid transform" in _frame_error(seven, 1)


def test_truncated_traj(replica):
    traj = replica / "traj.txt"
    lines = traj.read_text().splitlines()
    traj.write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(InputError, match=r"traj.txt: truncated: 3 poses for 4 frames"):
        open_scene(replica)
    traj.write_text("\n".join(lines[:2] + [" ".join(lines[2].split()[:15])] + lines[3:]) + "\n")
    with pytest.raises(InputError, match=r"traj.txt: line 3: expected 16 numbers \(a row-major 4x4\), found 15"):
        open_scene(replica)


def test_labels_that_do_not_decode(replica):
    write_labels(replica, [f"frame{i:06d}" for i in range(4)], sub="panoptic_pred")
    path = replica / "panoptic_pred" / "frame000002.png"
    path.write_bytes(b"not a png")
    assert _frame_error(replica) == f"{path}: label image does not decode as an 8-bit RGB PNG"
    (replica / "panoptic_pred" / "panoptic.json").write_text("[1, 2")
    with pytest.raises(InputError, match="panoptic.json: not a COCO panoptic JSON"):
        open_scene(replica)


def test_label_ids_missing_from_json(replica):
    write_labels(replica, [f"frame{i:06d}" for i in range(4)])
    path = replica / "panoptic_gt" / "frame000002.png"
    ids = np.ones((24, 32), np.int64)
    ids[0, 0] = 99
    cv2.imwrite(str(path), encode_ids(ids)[..., ::-1])
    assert _frame_error(replica) == f"{path}: segment ids [99] are not in panoptic.json"


def test_label_of_wrong_shape(replica):
    write_labels(replica, [f"frame{i:06d}" for i in range(4)], size=(10, 30))
    assert "label image is 10x30, which does not fit frames of 32x24" in _frame_error(replica)


def test_bad_cam_params(replica):
    (replica / "cam_params.json").write_text(json.dumps({"camera": {"w": 32}}))
    with pytest.raises(InputError, match=r"cam_params.json: expected"):
        open_scene(replica)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"fx": 0.0}, r"positive focal lengths \(fx=0,"),
        ({"fy": -500.0}, r"positive focal lengths \(fx=\S+, fy=-500"),
        ({"scale": 0}, "depth scale must be a positive number"),
    ],
)
def test_cam_params_that_cannot_project(replica, change, match):
    path = replica / "cam_params.json"
    cam = json.loads(path.read_text())
    cam["camera"].update(change)
    path.write_text(json.dumps(cam))
    with pytest.raises(InputError, match=match) as e:
        open_scene(replica)
    assert str(e.value).startswith(str(path))


def test_seven_scenes_intrinsics_with_zero_focal_length(seven):
    (seven / "camera-intrinsics.txt").write_text("0 0 16\n0 40 12\n0 0 1\n")
    with pytest.raises(InputError, match=r"camera-intrinsics.txt: the camera needs finite, positive focal"):
        open_scene(seven)


@pytest.mark.parametrize(
    "opts, match", [({"size": "1x1"}, "at least 8 pixels a side"), ({"scale": 0.01}, "gives 0x0 frames")]
)
def test_frames_too_small(replica, opts, match):
    from panotaichi.config import ReaderConfig
    from panotaichi.errors import ConfigError

    with pytest.raises(ConfigError, match=match):
        open_scene(replica, ReaderConfig(**opts))


def test_blank_depth_frame_is_a_bad_frame(replica):
    """An all-zero depth image (a sensor dropout) would be tracked on colour alone, silently off."""
    path = replica / "results" / "depth000002.png"
    cv2.imwrite(str(path), np.zeros((24, 32), np.uint16))
    assert (
        _frame_error(replica) == f"{path}: the depth of frame000002 is valid at 0.0% of its pixels "
        "(a blank frame); --skip-bad-frames passes over such frames"
    )
    from panotaichi.config import ReaderConfig

    scene = open_scene(replica, ReaderConfig(skip_bad_frames=True))
    assert [f.index for f in scene] == [0, 1, 3] and scene.skipped == 1
