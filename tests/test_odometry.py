"""Frame-to-frame RGB-D odometry: the relative pose against the synthetic room's true steps, its
refusals, and tracking started from it."""

import numpy as np
import pytest

from panotaichi.config import Config, ReaderConfig, SynthConfig, apply_overrides
from panotaichi.errors import ConfigError
from panotaichi.eval.trajectory import ate_rmse
from panotaichi.geometry import invert_pose
from panotaichi.io import open_scene
from panotaichi.slam import SlamCore
from panotaichi.slam.odometry import FrameOdometry
from panotaichi.slam.pose import rotation_angle_deg
from panotaichi.synth.generate import synth_scene


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "room"
    folder = synth_scene(out, SynthConfig(seed=3, frames=12, size="128x96"), progress=False)
    scene = open_scene(folder, ReaderConfig(prefetch=0))
    return scene.intrinsics, list(scene)


def test_steps_match_the_true_motion(frames):
    intr, fs = frames
    odo = FrameOdometry(intr)
    assert odo.step(fs[0]) is None  # nothing to compare the first frame with
    moved = []
    for a, b in zip(fs[:-1], fs[1:]):
        step = odo.step(b)
        truth = invert_pose(a.pose_gt) @ b.pose_gt
        moved.append(np.linalg.norm(truth[:3, 3]))
        assert step is not None
        assert np.linalg.norm(step[:3, 3] - truth[:3, 3]) < 1e-3
        assert rotation_angle_deg(step[:3, :3].T @ truth[:3, :3]) < 0.05
    assert np.median(moved) > 5e-3  # the camera moves, so the identity would fail the bound


def test_no_depth_and_reset_give_no_step(frames):
    intr, fs = frames
    odo = FrameOdometry(intr)
    odo.step(fs[0])
    assert odo.step(fs[1].with_(depth=np.zeros_like(fs[1].depth))) is None
    odo.reset()
    assert odo.step(fs[2]) is None
    assert odo.step(fs[3]) is not None
    with pytest.raises(ValueError, match="odometry method"):
        FrameOdometry(intr, "sift")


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
