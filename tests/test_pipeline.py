"""The pipeline's machinery with test doubles of the core and lifter (fast, deterministic).

Scheduling (threaded vs sequential give the same results; threads really overlap), a stage
failure and Ctrl-C mid-run (what is on disk afterwards), resume, and the recording read back.
"""

from __future__ import annotations

import _thread
import json
import threading
import time

import numpy as np
import pytest
import rerun_bindings

from panotaichi.config import Config, apply_overrides
from panotaichi.geometry import read_tum_trajectory
from panotaichi.io import open_scene
from panotaichi.pipeline import Runner, StageError, run
from panotaichi.pipeline.checkpoint import load_checkpoint
from panotaichi.record.readback import RrdContents, verify_rrd
from panotaichi.record.rerun_recorder import IMG
from tests.helpers.fakes import factories, fake_pose, tiny_scene

N = 8


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return tiny_scene(tmp_path_factory.mktemp("scene") / "s", frames=N)


def config(**sets) -> Config:
    over: dict = {"record": {"map_points_every": 3}, "pipeline": {"checkpoint_every": 3}}
    for key, value in sets.items():
        sec, name = key.split("__")
        over.setdefault(sec, {})[name] = value
    return apply_overrides(Config(), over)


def _expected(scene_dir) -> list[np.ndarray]:
    with open_scene(scene_dir) as s:
        return [fake_pose(f) for f in s]


def test_threaded_and_sequential_same_results_threads_overlap(scene, tmp_path):
    made_t, made_s = [], []
    m_t = run(
        scene,
        config(pipeline__shed_lifting=False),
        tmp_path / "t",
        core_factory=factories(0.02, made_t)[0],
        lifter_factory=factories(0.02, made_t)[1],
        progress=False,
    )
    m_s = run(
        scene,
        config(pipeline__sequential=True),
        tmp_path / "s",
        core_factory=factories(0.02, made_s)[0],
        lifter_factory=factories(0.02, made_s)[1],
        progress=False,
    )
    assert m_t["status"] == m_s["status"] == "complete" and m_t["frames"] == m_s["frames"] == N
    t_t, p_t = read_tum_trajectory(tmp_path / "t" / "trajectory.txt")
    t_s, p_s = read_tum_trajectory(tmp_path / "s" / "trajectory.txt")
    assert np.array_equal(t_t, np.arange(N)) and np.array_equal(t_t, t_s)
    assert np.allclose(p_t, p_s, atol=1e-9) and np.allclose(p_t, _expected(scene), atol=1e-8)
    for made in (made_t, made_s):
        core, lifter = made
        assert core.tracked == list(range(N))  # every stage sees the frames in order
        assert [i for w, i, *_ in core.calls if w == "map"] == list(range(N))
        assert lifter.lifted == list(range(N))  # lifting over every mapping window

    def overlaps(core):
        calls = {(w, i): (a, b) for w, i, a, b in core.calls}
        return [i for i in range(1, N - 1) if calls["track", i + 1][0] < calls["map", i][1]]

    assert overlaps(made_t[0]), "threaded: tracking of t+1 should run while t is mapped"
    assert not overlaps(made_s[0])
    # Frame 1 is tracked only after frame 0 is mapped (and recorded), in both modes.
    calls = {(w, i): (a, b) for w, i, a, b in made_t[0].calls}
    assert calls["track", 1][0] >= calls["map", 0][1]
    assert set(m_t["seconds_per_frame"]) == {"reader", "tracking", "mapping", "lifting", "recording"}


def test_no_overlap_option_tracks_after_mapping(scene, tmp_path):
    made = []
    core_f, lift_f = factories(0.02, made)
    run(
        scene,
        config(pipeline__overlap=False),
        tmp_path / "r",
        core_factory=core_f,
        lifter_factory=lift_f,
        progress=False,
    )
    calls = {(w, i): (a, b) for w, i, a, b in made[0].calls}
    assert all(calls["track", i + 1][0] >= calls["map", i][1] for i in range(N - 1))


def _check_partial(run_dir, before: int):
    """After a failure or interrupt: trajectory of frames 0..k-1 (k <= before), valid .rrd with the
    same frames, a checkpoint holding that trajectory, metrics.json."""
    stamps, poses = read_tum_trajectory(run_dir / "trajectory.txt")
    k = len(stamps)
    assert 1 <= k <= before and np.array_equal(stamps, np.arange(k))
    rrd = run_dir / "recording.rrd"
    assert rerun_bindings.check_for_rrd_footer(str(rrd))
    ok, out = verify_rrd(rrd)
    assert ok, out
    logged = RrdContents(rrd).poses()
    assert sorted(logged) == list(range(k))
    ck = load_checkpoint(run_dir)
    assert [r[0] for r in ck["rows"]] == list(range(k))
    assert np.allclose(np.array([r[3] for r in ck["rows"]]), poses, atol=1e-8)
    return k


@pytest.mark.parametrize("sequential", [False, True])
def test_stage_failure_mid_run_then_resume(scene, tmp_path, sequential):
    cfg = config(pipeline__sequential=sequential, pipeline__fail_at="mapping:5")
    core_f, lift_f = factories(0.01)
    with pytest.raises(StageError) as err:
        run(scene, cfg, tmp_path / "r", core_factory=core_f, lifter_factory=lift_f, progress=False)
    assert err.value.stage == "mapping" and err.value.frame == 5 and "pipeline.fail_at" in str(err.value)
    k = _check_partial(tmp_path / "r", before=5)
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["status"] == "failed"
    # An existing run folder is not overwritten by accident.
    with pytest.raises(Exception, match="--resume"):
        run(scene, config(), tmp_path / "r", core_factory=core_f, lifter_factory=lift_f, progress=False)
    made = []
    core_f, lift_f = factories(0.0, made)
    m = run(
        scene,
        config(pipeline__sequential=sequential),
        tmp_path / "r",
        resume=True,
        core_factory=core_f,
        lifter_factory=lift_f,
        progress=False,
    )
    assert m["status"] == "complete" and m["frames"] == N and m["frames_this_session"] == N - k
    assert made[0].tracked[-(N - k) :] == list(range(k, N))  # continued after the last frame done
    stamps, poses = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    assert np.array_equal(stamps, np.arange(N)) and np.allclose(poses, _expected(scene), atol=1e-8)
    # The earlier part of the recording was merged back: one .rrd with every frame.
    assert not list((tmp_path / "r").glob("recording.part*.rrd"))
    assert sorted(RrdContents(tmp_path / "r" / "recording.rrd").poses()) == list(range(N))


def _interrupting(core_f, at: int = 3):
    """A core factory whose cores press Ctrl-C (KeyboardInterrupt in the main thread) at frame `at`."""

    def make(cfg, intr):
        core = core_f(cfg, intr)
        track = core.track

        def track_and_interrupt(frame):
            if frame.index == at:
                _thread.interrupt_main()
            return track(frame)

        core.track = track_and_interrupt
        return core

    return make


def test_ctrl_c_in_process_keeps_outputs(scene, tmp_path):
    """Ctrl-C at frame 3: stops, writes, re-raises."""
    core_f, lift_f = factories(0.05)
    with pytest.raises(KeyboardInterrupt):
        run(scene, config(), tmp_path / "r", core_factory=_interrupting(core_f), lifter_factory=lift_f, progress=False)
    _check_partial(tmp_path / "r", before=4)
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["status"] == "interrupted"


def test_the_final_lifting_pass_runs_once_a_run_is_complete(scene, tmp_path):
    made: list = []
    core_f, lift_f = factories(made=made)
    m = run(scene, config(), tmp_path / "r", core_factory=core_f, lifter_factory=lift_f, progress=False)
    lifter = made[1]
    assert lifter.refined == [f"after frame {N - 1}"] and m["final_lifting_steps"] == 0
    assert load_checkpoint(tmp_path / "r")["lifter"] == lifter.state_dict()  # saved after the pass
    core_f, lift_f = factories(0.05, made := [])
    with pytest.raises(KeyboardInterrupt):
        run(scene, config(), tmp_path / "i", core_factory=_interrupting(core_f), lifter_factory=lift_f, progress=False)
    assert made[1].refined == []  # an interrupted run resumes from the map as streamed


def test_recording_has_every_frame_and_the_trajectory(scene, tmp_path):
    core_f, lift_f = factories()
    run(scene, config(), tmp_path / "r", core_factory=core_f, lifter_factory=lift_f, progress=False)
    rrd = RrdContents(tmp_path / "r" / "recording.rrd")
    assert rrd.blueprints == 1
    frames = set(range(N))
    for sub, comp in [
        ("input/rgb", "EncodedImage:blob"),
        ("input/depth", "DepthImage:buffer"),
        ("render/rgb", "EncodedImage:blob"),
        ("render/depth", "DepthImage:buffer"),
        ("render/semantic", "SegmentationImage:buffer"),
        ("render/instance", "SegmentationImage:buffer"),
        ("input/semantic", "SegmentationImage:buffer"),
        ("input/instance", "SegmentationImage:buffer"),
    ]:
        assert rrd.frames(f"{IMG}/{sub}", comp) == frames, sub
    for name in (
        "tracking/loss",
        "tracking/iterations",
        "quality/psnr",
        "quality/depth_l1_cm",
        "map/gaussians",
        "time/tracking_ms",
        "time/mapping_ms",
    ):
        assert rrd.frames(f"metrics/{name}", "Scalars:scalars") == frames, name
    assert rrd.frames("world/map", "Points3D:positions") == {0, 3, 6}
    assert rrd.rows[f"{IMG}/render/semantic"]["AnnotationContext:context"]  # class names and colours
    stamps, poses = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    logged = rrd.poses()
    assert np.allclose(np.array([logged[i] for i in range(N)]), poses, atol=1e-5)  # float32 in the .rrd
    assert np.allclose(rrd.last_strip("world/trajectory/estimated"), poses[:, :3, 3], atol=1e-5)
    gt = rrd.last_strip("world/trajectory/gt")
    assert gt.shape == (N, 3) and not np.allclose(gt, poses[:, :3, 3])  # the fake drifts 1 mm per frame
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["ate_rmse_cm_online"] > 0 and metrics["gaussians"] == 4 * N


def test_runner_reraises_first_error_and_stops_every_thread():
    class Boom:
        name = "boom"

        def process(self, f):
            if f.index == 2:
                raise ValueError("bad frame")
            return f

    class Slow:
        name = "slow"

        def process(self, f):
            time.sleep(0.01)
            return f

    from panotaichi.types import Frame

    def frames():
        for i in range(1000):
            yield Frame(i, i, float(i), f"f{i}", np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.float32), None)

    before = threading.active_count()
    for sequential in (False, True):
        with pytest.raises(StageError, match="stage boom failed at frame 2: ValueError: bad frame"):
            Runner(frames(), [Slow(), Boom(), Slow()], sequential=sequential).run()
    assert threading.active_count() == before


def test_threaded_runner_sheds_load_of_a_slow_stage_that_may():
    """A slow stage with `sheds` skips the frames that newer ones wait behind, in threaded mode
    only: every frame still reaches the end, in order, and the last one is processed."""
    from panotaichi.types import Frame

    class SlowLift:
        name = "lifting"

        def __init__(self, max_skips=0):
            self.sheds, self.max_skips, self.done, self.skipped = True, max_skips, [], []

        def process(self, f):
            time.sleep(0.02)
            self.done.append(f.index)
            return f

        def skip(self, f):
            self.skipped.append(f.index)
            return f

    class Collect:
        name = "recording"

        def __init__(self):
            self.seen = []

        def process(self, f):
            self.seen.append(f.index)
            return f

    def frames(n=30):
        for i in range(n):
            yield Frame(i, i, float(i), f"f{i}", np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.float32), None)

    for sequential, max_skips in ((False, 0), (False, 1), (True, 0)):
        lift, out = SlowLift(max_skips), Collect()
        runner = Runner(frames(), [lift, out], sequential=sequential, queue_size=4)
        runner.run()
        assert out.seen == list(range(30)) and runner.done == 30
        assert sorted(lift.done + lift.skipped) == list(range(30)) and lift.done[-1] == 29
        if sequential:
            assert lift.skipped == []
        else:  # the source outruns a 20 ms stage: frames wait, and all but the newest are skipped
            assert len(lift.skipped) > 5, lift.skipped
        if max_skips == 1:  # ... but never two in a row
            assert not set(lift.skipped) & {i + 1 for i in lift.skipped}, lift.skipped
        elif not sequential:  # unbounded, runs of skips happen
            assert set(lift.skipped) & {i + 1 for i in lift.skipped}, lift.skipped


def test_slow_lifting_is_shed_in_a_threaded_run(scene, tmp_path):
    """With a lifter slower than tracking and mapping, a threaded run lifts fewer frames (always
    the last), logs the skips as events, and still records every frame; --sequential lifts all."""
    from tests.helpers.fakes import FakeLifter

    class SlowLifter(FakeLifter):
        def lift(self, window, replay=None):
            time.sleep(0.15)
            return super().lift(window, replay)

    for sequential in (False, True):
        made = []

        def lift_f(cfg, intrinsics, categories, gmap):
            made.append(SlowLifter(cfg, intrinsics, categories, gmap))
            return made[-1], None

        out = tmp_path / f"seq{sequential}"
        m = run(
            scene,
            config(pipeline__sequential=sequential),
            out,
            core_factory=factories()[0],
            lifter_factory=lift_f,
            progress=False,
        )
        lifted = made[0].lifted
        assert m["status"] == "complete" and m["frames"] == N and lifted[-1] == N - 1
        rrd = RrdContents(out / "recording.rrd")
        assert rrd.frames(f"{IMG}/render/instance", "SegmentationImage:buffer") == set(range(N))
        skips = [t for t in rrd.texts() if "lifting skipped" in t]
        if sequential:
            assert lifted == list(range(N)) and not skips
        else:
            assert len(lifted) < N and len(skips) == N - len(lifted), (lifted, skips)


def test_skipped_frame_is_an_event_and_a_gap(scene, tmp_path):
    import shutil

    bad = tmp_path / "scene"
    shutil.copytree(scene, bad)
    (bad / "results" / "frame000003.jpg").write_bytes(b"not a jpeg")
    core_f, lift_f = factories()
    m = run(
        bad,
        config(reader__skip_bad_frames=True),
        tmp_path / "r",
        core_factory=core_f,
        lifter_factory=lift_f,
        progress=False,
    )
    assert m["status"] == "complete" and m["frames"] == N - 1
    stamps, _ = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    assert 3 not in stamps.tolist() and len(stamps) == N - 1
    flat = " ".join(RrdContents(tmp_path / "r" / "recording.rrd").texts())
    assert "frames 3..3 skipped" in flat and "frame000003" in flat  # the gap and the reader's warning


def test_scene_without_pseudo_labels_runs_geometry_only(scene, tmp_path, capsys):
    import shutil

    plain = tmp_path / "scene"
    shutil.copytree(scene, plain, ignore=shutil.ignore_patterns("panoptic_pred"))
    made = []
    core_f, lift_f = factories(0.0, made)
    m = run(plain, config(), tmp_path / "r", core_factory=core_f, lifter_factory=lift_f, progress=False)
    assert "geometry only: the scene has no pseudo-labels" in capsys.readouterr().err
    assert m["status"] == "complete" and m["panoptic"] is False and len(made) == 1  # no lifter was built
    assert not (tmp_path / "r" / "panoptic").exists() and len(list((tmp_path / "r" / "renders").glob("*"))) == 2 * N
    rrd = RrdContents(tmp_path / "r" / "recording.rrd")
    assert not rrd.frames(f"{IMG}/render/semantic", "SegmentationImage:buffer")
    assert rrd.frames(f"{IMG}/render/rgb", "EncodedImage:blob") == set(range(N))


def _with_bad_frame(scene, tmp_path, index: int):
    import shutil

    bad = tmp_path / "scene"
    shutil.copytree(scene, bad)
    (bad / "results" / f"frame{index:06d}.jpg").write_bytes(b"not a jpeg")
    return bad


def test_bad_first_frame_is_skipped_and_the_count_kept(scene, tmp_path):
    core_f, lift_f = factories()
    m = run(
        _with_bad_frame(scene, tmp_path, 0),
        config(reader__skip_bad_frames=True),
        tmp_path / "r",
        core_factory=core_f,
        lifter_factory=lift_f,
        progress=False,
    )
    assert m["status"] == "complete" and m["frames"] == N - 1 and m["skipped_frames"] == 1
    stamps, _ = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    assert len(stamps) == N - 1 and 0 not in stamps.tolist()


@pytest.mark.parametrize("sequential", [False, True])
def test_bad_frame_without_skipping_keeps_the_frames_before_it(scene, tmp_path, sequential):
    core_f, lift_f = factories(0.1)  # slow stages: the reader meets the bad frame with frames in flight
    with pytest.raises(StageError, match="reader"):
        run(
            _with_bad_frame(scene, tmp_path, 3),
            config(pipeline__sequential=sequential, pipeline__checkpoint_every=0),
            tmp_path / "r",
            core_factory=core_f,
            lifter_factory=lift_f,
            progress=False,
        )
    stamps, _ = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
    assert len(stamps) == 3
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["status"] == "failed" and m["frames"] == 3


def test_renders_recorded_every_kth_frame_inputs_every_frame(scene, tmp_path):
    core_f, lift_f = factories()
    run(
        scene,
        config(record__renders_every=3),
        tmp_path / "r",
        core_factory=core_f,
        lifter_factory=lift_f,
        progress=False,
    )
    rrd = RrdContents(tmp_path / "r" / "recording.rrd")
    assert rrd.frames(f"{IMG}/render/rgb", "EncodedImage:blob") == {0, 3, 6}
    assert rrd.frames(f"{IMG}/render/semantic", "SegmentationImage:buffer") == {0, 3, 6}
    assert rrd.frames(f"{IMG}/input/rgb", "EncodedImage:blob") == set(range(N)) and sorted(rrd.poses()) == list(
        range(N)
    )


def test_a_recording_sink_that_never_finishes_does_not_hang_the_run(scene, tmp_path, monkeypatch):
    """rerun's disconnect can wait forever once its file writer died of a failed write (a full
    disk, seen on a 1 MB tmpfs); the run must still end, with the recording reported cut."""
    import rerun as rr

    from panotaichi.errors import OutputError
    from panotaichi.record import rerun_recorder

    release, real = threading.Event(), rr.RecordingStream.disconnect

    def hang(self):
        release.wait()
        real(self)

    monkeypatch.setattr(rr.RecordingStream, "disconnect", hang)
    monkeypatch.setattr(rerun_recorder, "DISCONNECT_TIMEOUT_S", 0.5)
    core_f, lift_f = factories()
    try:
        with pytest.raises(OutputError, match=r"recording.rrd \(cut short\)"):
            run(scene, config(), tmp_path / "r", core_factory=core_f, lifter_factory=lift_f, progress=False)
        assert rerun_recorder.STUCK.is_set()
        stamps, _ = read_tum_trajectory(tmp_path / "r" / "trajectory.txt")
        assert len(stamps) == N  # everything else was written
    finally:
        release.set()
        rerun_recorder.STUCK.clear()
