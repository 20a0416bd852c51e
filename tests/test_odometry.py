"""RGB-D odometry: the poses against the synthetic room's true steps, its
refusals, and tracking started from it."""

import numpy as np
import pytest

from panotaichi.config import Config, ReaderConfig, SynthConfig, apply_overrides
from panotaichi.errors import ConfigError
from panotaichi.eval.trajectory import ate_rmse
from panotaichi.geometry import invert_pose, make_pose
from panotaichi.io import open_scene
from panotaichi.slam import SlamCore
from panotaichi.slam.odometry import FrameOdometry, agrees
from panotaichi.slam.pose import rotation_angle_deg
from panotaichi.synth.generate import synth_scene


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "room"
    folder = synth_scene(out, SynthConfig(seed=3, frames=12, size="128x96"), progress=False)
    scene = open_scene(folder, ReaderConfig(prefetch=0))
    return scene.intrinsics, list(scene)


def _chain(odo: FrameOdometry, fs, expected=None) -> list[np.ndarray]:
    """The poses the odometry predicts along fs, settling each at its prediction (the first frame at
    its true pose); expected(i) gives the pose frame i is expected at (None: no expectation)."""
    poses = [fs[0].pose_gt]
    assert odo.predict(fs[0]) is None  # nothing to register the first frame to
    odo.settle(fs[0].pose_gt)
    for i, f in enumerate(fs[1:], 1):
        pose = odo.predict(f, None if expected is None else expected(i))
        assert pose is not None
        odo.settle(pose)
        poses.append(pose)
    return poses


def test_steps_match_the_true_motion(frames):
    intr, fs = frames
    poses = _chain(FrameOdometry(intr), fs)
    moved = []
    for (a, b), (pa, pb) in zip(zip(fs[:-1], fs[1:]), zip(poses[:-1], poses[1:])):
        step, truth = invert_pose(pa) @ pb, invert_pose(a.pose_gt) @ b.pose_gt
        moved.append(np.linalg.norm(truth[:3, 3]))
        assert np.linalg.norm(step[:3, 3] - truth[:3, 3]) < 1e-3
        assert rotation_angle_deg(step[:3, :3].T @ truth[:3, :3]) < 0.05
    assert np.median(moved) > 5e-3  # the camera moves, so the identity would fail the bound


def test_a_reference_frame_every_k_frames(frames):
    """With anchor_every = 4 each frame is registered to the last fourth frame, not chained: the poses
    stay as close to the truth as the chain's, and a frame settled 1 cm off moves none of the frames
    after it up to the next reference (in a chain it moves them all)."""
    intr, fs = frames
    for f, pose in zip(fs, _chain(FrameOdometry(intr, anchor_every=4), fs)):
        assert np.linalg.norm(pose[:3, 3] - f.pose_gt[:3, 3]) < 2e-3
    for every, moved in ((4, False), (1, True)):
        odo = FrameOdometry(intr, anchor_every=every)
        odo.predict(fs[0])
        odo.settle(fs[0].pose_gt)
        for i, f in enumerate(fs[1:8], 1):
            pose = odo.predict(f)
            off = np.linalg.norm(pose[:3, 3] - f.pose_gt[:3, 3])
            if i in (6, 7):  # after frame 5, which is settled 1 cm off; frame 4 is the reference
                assert (abs(off - 0.01) < 2e-3) if moved else (off < 2e-3), (every, i, off)
            odo.settle(make_pose(np.eye(3), np.array([0.01, 0.0, 0.0])) @ pose if i == 5 else pose)


def test_a_reference_that_disagrees_gives_way_to_the_previous_frame(frames):
    """An expectation the reference's registration misses by more than AGREE_M puts the previous
    frame's in its place: the poses then follow the frame-to-frame chain exactly."""
    intr, fs = frames
    chain = _chain(FrameOdometry(intr), fs)
    far = lambda i: make_pose(np.eye(3), np.array([0.0, 0.05, 0.0])) @ fs[i].pose_gt  # noqa: E731
    odo = FrameOdometry(intr, anchor_every=4)
    refused = _chain(odo, fs, expected=far)
    assert odo.refused == 8  # frames 2, 3, 4, 6, 7, 8, 10, 11: those one step after a reference are not
    for a, b in zip(chain, refused):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert agrees(fs[1].pose_gt, fs[1].pose_gt) and not agrees(fs[1].pose_gt, far(1))


def test_no_depth_and_reset_give_no_step(frames):
    intr, fs = frames
    odo = FrameOdometry(intr)
    odo.predict(fs[0])
    odo.settle(fs[0].pose_gt)
    assert odo.predict(fs[1].with_(depth=np.zeros_like(fs[1].depth))) is None
    odo.settle(fs[1].pose_gt)
    assert odo.predict(fs[2]) is None  # the previous frame has no depth to register to
    odo.settle(fs[2].pose_gt)
    assert odo.predict(fs[3]) is not None
    odo.reset()
    assert odo.predict(fs[4]) is None
    with pytest.raises(ValueError, match="odometry method"):
        FrameOdometry(intr, "sift")
    with pytest.raises(ValueError, match="anchor_every"):
        FrameOdometry(intr, anchor_every=0)


def _untracked_ate(frames, init: str) -> float:
    """ATE of the starting guesses alone (no tracking iterations) over the frames."""
    intr, fs = frames
    cfg = apply_overrides(Config(), {"tracking": {"iterations": 0, "init": init}, "mapping": {"iterations": 2}})
    core = SlamCore(cfg, intr)
    est = []
    for f in fs:
        r = core.track(f)
        core.map(f, r.pose)
        est.append(r.pose[:3, 3])
    return ate_rmse(np.array(est), np.array([f.pose_gt[:3, 3] for f in fs]))


def test_tracking_starts_from_the_odometry_guess(frames):
    odometry, velocity = _untracked_ate(frames, "odometry"), _untracked_ate(frames, "velocity")
    assert odometry < 2e-3, f"{100 * odometry:.2f} cm"
    assert velocity > 3 * odometry


def test_unknown_init_is_a_config_error():
    with pytest.raises(ConfigError, match="tracking.init = 'flow'"):
        apply_overrides(Config(), {"tracking": {"init": "flow"}})
    with pytest.raises(ConfigError, match="tracking.odometry_anchor_every = 0: must be at least 1"):
        apply_overrides(Config(), {"tracking": {"odometry_anchor_every": 0}})


def test_the_run_says_where_tracking_started(frames, tmp_path):
    """A frame without usable depth gets no odometry step: tracking starts from constant velocity,
    the recording's log says so, and metrics.json's counts (RecordingStage.starts) tell the two apart."""
    from panotaichi.config import RecordConfig
    from panotaichi.pipeline.stages import RecordingStage, TrackingStage, Trajectory

    intr, fs = frames
    cfg = apply_overrides(Config(), {"tracking": {"iterations": 2, "init": "odometry"}, "mapping": {"iterations": 2}})
    core = SlamCore(cfg, intr)
    tracking = TrackingStage(core)
    record = RecordingStage(core, None, Trajectory(tmp_path / "t.txt"), None, cfg=RecordConfig(renders_every=100))
    blind = fs[3].with_(depth=np.where(np.arange(fs[3].depth.shape[1]) < 4, fs[3].depth, 0.0).astype(np.float32))
    starts, said = [], []
    for f in [fs[0], fs[1], fs[2], blind]:
        f = tracking.process(f)
        core.map(f, f.results.pose)
        f = record.process(f)
        starts.append(f.results.track.start)
        said.append([text for _, text in f.results.events if "constant velocity" in text])
    assert starts == ["", "odometry", "odometry", "constant velocity"]
    assert said == [[], [], [], ["frame 3: no odometry step, tracking started from constant velocity"]]
    assert record.starts == {"odometry": 2, "constant velocity": 1}
