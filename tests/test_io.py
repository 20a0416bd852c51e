"""Scene readers on tiny synthetic scenes written in every file layout; options; prefetching.

The scenes look at a tilted plane whose depth is known in closed form for any camera pose, so
a reader's pose convention is checked by moving frame 0's depth points into the last frame.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from panotaichi.config import ReaderConfig
from panotaichi.errors import InputError
from panotaichi.io import detect_layout, open_scene
from panotaichi.io.prefetch import Prefetcher
from panotaichi.types import Intrinsics
from tests.helpers.scene_files import (
    H,
    K,
    W,
    make_frames,
    reprojection_error,
    write_7scenes,
    write_labels,
    write_replica,
    write_scannet,
    write_tum,
)


@pytest.mark.parametrize(
    "layout,writer,lossless",
    [
        ("replica", write_replica, False),
        ("7scenes", write_7scenes, True),
        ("tum", write_tum, True),
        ("scannet", write_scannet, False),
    ],
)
def test_layout_roundtrip(tmp_path, layout, writer, lossless):
    frames = make_frames(6)
    root = writer(tmp_path / f"rgbd_{layout}", frames)
    assert detect_layout(root) == layout
    scene = open_scene(root, ReaderConfig(register_color=False))  # 7-Scenes: colour as written
    assert scene.layout == layout and len(scene) == 6 and scene.has_poses
    assert scene.intrinsics == K
    got = list(scene)
    assert [f.index for f in got] == list(range(6))
    for f, (c, d, T) in zip(got, frames):
        assert f.color.dtype == np.uint8 and f.color.shape == (H, W, 3)
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        if lossless:
            assert np.array_equal(f.color, c)
        else:  # JPEG: the random texture survives only roughly, but its channels must not swap
            assert np.corrcoef(f.color.ravel().astype(float), c.ravel())[0, 1] > 0.5
        assert np.allclose(f.depth, d, atol=1e-3)  # quantisation of the uint16 PNG
        assert np.allclose(f.pose_gt, T, atol=1e-9)
    assert reprojection_error(got[0], got[-1]) < 0.005


def test_frame_ids_timestamps_and_names(tmp_path):
    frames = make_frames(3)
    tum = open_scene(write_tum(tmp_path / "tum", frames))
    f = tum.frame(1)
    assert f.timestamp == pytest.approx(100 + 1 / 30, abs=1e-6) and f.frame_id == 1
    assert f.name == f"{100 + 1 / 30:.6f}"
    seven = open_scene(write_7scenes(tmp_path / "7s", frames)).frame(2)
    assert (seven.frame_id, seven.timestamp, seven.name) == (2, 2.0, "frame-000002")
    rep = open_scene(write_replica(tmp_path / "rep", frames)).frame(2)
    assert (rep.frame_id, rep.timestamp, rep.name) == (2, 2.0, "frame000002")


def test_tum_intrinsics_from_freiburg_name(tmp_path):
    root = write_tum(
        tmp_path / "rgbd_dataset_freiburg3_office", make_frames(2, Intrinsics(535.4, 539.2, 320.1, 247.6, W, H))
    )
    (root / "intrinsics.txt").unlink()
    K3 = open_scene(root).intrinsics
    assert (K3.fx, K3.fy, K3.cx, K3.cy) == (535.4, 539.2, 320.1, 247.6)
    other = write_tum(tmp_path / "mystery", make_frames(2))
    (other / "intrinsics.txt").unlink()
    with pytest.raises(InputError, match="mystery: cannot tell the camera.*freiburg"):
        open_scene(other)


def test_tum_pairs_nearest_depth_and_drops_unmatched(tmp_path):
    root = write_tum(tmp_path / "tum", make_frames(3), dt_depth=10.0)  # every depth too far in time
    with pytest.raises(InputError, match="no colour frame has a depth frame and a pose"):
        open_scene(root)


def test_scannet_colour_resized_to_depth(tmp_path):
    frames = make_frames(2)
    scene = open_scene(write_scannet(tmp_path / "scan", frames, color_scale=2))
    f = scene.frame(0)
    assert f.color.shape == (H, W, 3) and scene.intrinsics == K


def test_replica_default_camera_and_center_fix(tmp_path):
    root = write_replica(tmp_path / "rep", make_frames(2), cam_params=False)
    with pytest.raises(InputError, match="no cam_params.json.*32x24.*1200x680"):
        open_scene(root)
    write_replica(tmp_path / "rep", make_frames(2))
    fixed = open_scene(root, ReaderConfig(replica_center_fix=True)).intrinsics
    assert (fixed.cx, fixed.cy) == (K.cx - 0.5, K.cy - 0.5)


def test_format_forced(tmp_path):
    root = write_7scenes(tmp_path / "s", make_frames(2))
    assert open_scene(root, ReaderConfig(format="7scenes")).layout == "7scenes"
    with pytest.raises(InputError, match="not a Replica scene"):
        open_scene(root, ReaderConfig(format="replica"))


# ------------------------------------------------------------------------------------------ options


def test_start_stride_max_frames(tmp_path):
    root = write_7scenes(tmp_path / "s", make_frames(10))
    scene = open_scene(root, ReaderConfig(start=1, stride=3, max_frames=2))
    assert len(scene) == 2 and scene.native_frames == 10
    assert [(f.index, f.frame_id) for f in scene] == [(0, 1), (1, 4)]
    assert [f.frame_id for f in open_scene(root, ReaderConfig(start=7))] == [7, 8, 9]
    with pytest.raises(Exception, match="--start 10 is past the last frame"):
        open_scene(root, ReaderConfig(start=10))


def test_resize_size_and_scale(tmp_path):
    frames = make_frames(3)
    root = write_7scenes(tmp_path / "s", frames)
    write_labels(root, [f"frame-{i:06d}" for i in range(3)])
    # Colour as stored: this checks resizing alone (registration moves labels with the colour).
    scene = open_scene(root, ReaderConfig(size="16x12", register_color=False))
    assert scene.intrinsics == K.resized(16, 12)
    f = scene.frame(0)
    assert f.color.shape == (12, 16, 3) and f.depth.shape == (12, 16) and f.intrinsics == scene.intrinsics
    # Depth and labels are resized nearest-neighbour: every value is one of the originals.
    assert np.all(np.isin(f.depth, open_scene(root).frame(0).depth))
    assert set(np.unique(f.gt_labels.ids)) == {1, 7}
    # Nearest resampling at half size keeps the plane geometry with the scaled intrinsics.
    assert reprojection_error(f, scene.frame(2)) < 0.02
    up = open_scene(root, ReaderConfig(scale=1.5))
    assert (up.intrinsics.width, up.intrinsics.height) == (48, 36) and up.frame(0).color.shape == (36, 48, 3)
    with pytest.raises(Exception, match="--size '16by12'"):
        open_scene(root, ReaderConfig(size="16by12"))


def test_labels_beside_scene(tmp_path):
    root = write_replica(tmp_path / "rep", make_frames(3))
    write_labels(root, ["frame000000", "frame000002"], sub="panoptic_pred")
    scene = open_scene(root)
    assert scene.has_pseudo_labels and not scene.has_gt_labels and set(scene.categories) == {1, 5}
    labels = [f.pseudo_labels for f in scene]
    assert labels[1] is None  # frame 1 is not annotated
    assert labels[0].segments[7].category_id == 5 and labels[2].ids.shape == (H, W)


def test_skip_bad_frames(tmp_path, caplog):
    root = write_7scenes(tmp_path / "s", make_frames(6))
    (root / "frame-000003.color.png").write_bytes(b"garbage")
    with pytest.raises(InputError, match=r"frame-000003.color.png: colour image does not decode"):
        list(open_scene(root))
    scene = open_scene(root, ReaderConfig(skip_bad_frames=True))
    with caplog.at_level("WARNING"):
        got = [f.frame_id for f in scene]
    assert got == [0, 1, 2, 4, 5] and scene.skipped == 1
    assert "skipping frame frame-000003" in caplog.text and "does not decode" in caplog.text


# ------------------------------------------------------------------------------------------ prefetch


def test_prefetch_is_bounded_and_ordered():
    produced = []

    def load(i):
        produced.append(i)
        return i * i

    pf = Prefetcher(load, range(50), depth=3)
    out = []
    for i, result, err in pf:
        time.sleep(0.002)
        # The thread may hold one decoded item while it waits on the full queue.
        assert len(produced) - len(out) <= 3 + 2
        out.append(result)
    assert out == [i * i for i in range(50)]
    pf.close()


def test_prefetch_close_early_stops_thread():
    pf = Prefetcher(lambda i: np.zeros(1000), iter(range(10**9)), depth=2)
    next(iter(pf))
    pf.close()
    assert not pf.alive


def test_prefetch_error_reraised_in_consumer(tmp_path):
    root = write_7scenes(tmp_path / "s", make_frames(4))
    scene = open_scene(root, ReaderConfig(skip_bad_frames=True))
    scene._src.load = lambda e: 1 / 0  # a programming error, not bad input: never skipped
    with pytest.raises(ZeroDivisionError):
        list(scene)


def test_scene_iteration_stopped_early_ends_thread(tmp_path):
    scene = open_scene(write_7scenes(tmp_path / "s", make_frames(8)), ReaderConfig(prefetch=2))
    it = iter(scene)
    next(it)
    assert any(t.name == "panotaichi-prefetch" for t in threading.enumerate())
    it.close()
    scene.close()
    assert not any(t.name == "panotaichi-prefetch" for t in threading.enumerate())


def test_streaming_memory_stays_flat(tmp_path):
    """Peak memory while streaming 40 frames is a few frames' worth, not the sequence's."""
    import tracemalloc

    Kb = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    root = write_7scenes(tmp_path / "s", make_frames(40, Kb))
    np.savetxt(root / "camera-intrinsics.txt", Kb.K)
    scene = open_scene(root, ReaderConfig(prefetch=2))
    frame_bytes = 64 * 48 * (3 + 4)
    tracemalloc.start()
    try:
        n = 0
        for f in scene:
            n += 1
            time.sleep(0.001)  # a consumer slower than the decoder lets the queue fill up
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert n == 40
    assert peak < 12 * frame_bytes + 200_000  # queue (2) + in flight + decode temporaries + bookkeeping
