"""`panotaichi stream` with the real SLAM core: Ctrl-C to a subprocess, resume, a failing stage,
the MCAP and the evaluation, on a tiny synthetic scene with few iterations."""

from __future__ import annotations

import json
import shutil
import os
import signal
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest
import rerun_bindings

from panotaichi.cli import main
from panotaichi.eval.trajectory import ate_rmse
from panotaichi.io import open_scene
from panotaichi.geometry import read_tum_trajectory
from panotaichi.pipeline.checkpoint import load_checkpoint
from panotaichi.record.readback import RrdContents, has_footer, rerun_cli, verify_rrd
from panotaichi.record.rerun_recorder import IMG
from tests.conftest import ROOT
from tests.helpers import FAST
from tests.helpers.fakes import tiny_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return tiny_scene(tmp_path_factory.mktemp("scene") / "s", frames=14, size="40x30")


def _frames_in(run_dir):
    stamps, _ = read_tum_trajectory(run_dir / "trajectory.txt")
    return len(stamps)


@pytest.mark.parametrize(
    "sig, code, said",
    [
        (signal.SIGINT, 130, "interrupted"),
        (signal.SIGTERM, 143, "terminated (SIGTERM)"),
        (signal.SIGHUP, 129, "terminated (SIGHUP)"),
    ],
)
def test_signal_to_subprocess_then_resume(scene, tmp_path, sig, code, said):
    run_dir = tmp_path / "r"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "panotaichi", "stream", str(scene), "--out", str(run_dir), "--no-panoptic", *FAST],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    traj = run_dir / "trajectory.txt"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if traj.is_file() and len(traj.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"stream ended before the interrupt: {proc.stderr.read()[-2000:]}"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err[-2000:]
    assert said in err and "--resume" in err
    k = _frames_in(run_dir)
    assert 2 <= k < 14
    assert rerun_bindings.check_for_rrd_footer(str(run_dir / "recording.rrd"))
    assert sorted(RrdContents(run_dir / "recording.rrd").poses()) == list(range(k))
    assert (run_dir / "checkpoint.pt").is_file() and (run_dir / "map.ply").is_file()
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "interrupted"
    _, before = read_tum_trajectory(run_dir / "trajectory.txt")

    assert main(["stream", str(scene), "--resume", str(run_dir), *FAST]) == 0
    stamps, poses = read_tum_trajectory(run_dir / "trajectory.txt")
    assert np.array_equal(stamps, np.arange(14)) and np.allclose(poses[:k], before, atol=1e-9)
    # The core went on from the checkpoint (its state holds the poses of frames 0.. k-1 too), not
    # from a fresh map initialised at frame k.
    assert sorted(load_checkpoint(run_dir)["core"]["poses"]) == list(range(14))
    rrd = RrdContents(run_dir / "recording.rrd")
    assert sorted(rrd.poses()) == list(range(14))
    assert rrd.frames(f"{IMG}/render/rgb", "EncodedImage:blob") == set(range(14))
    assert json.loads((run_dir / "metrics.json").read_text())["frames_this_session"] == 14 - k


def test_ctrl_c_again_while_exiting_still_exits_130(scene, tmp_path):
    run_dir = tmp_path / "r"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "panotaichi", "stream", str(scene), "--out", str(run_dir), "--no-panoptic", *FAST],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    traj, deadline = run_dir / "trajectory.txt", time.time() + 120
    while time.time() < deadline and not (traj.is_file() and traj.read_text().count("\n") >= 2):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    said = []
    for line in proc.stderr:  # the command has finished once it says so; the interpreter then exits
        said.append(line)
        if "interrupted;" in line:
            break
    while proc.poll() is None:  # Ctrl-C pressed again and again while it exits
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
    said.append(proc.stderr.read())
    assert proc.wait(timeout=60) == 130, "".join(said)[-2000:]


def _stream_until(scene, run_dir, frames: int, *args) -> None:
    """A `stream` subprocess SIGKILLed once its trajectory holds `frames` poses (it may hold more)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "panotaichi", "stream", str(scene), *args, *FAST],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    traj, deadline = run_dir / "trajectory.txt", time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if traj.is_file() and len(traj.read_text().splitlines()) >= frames:
            break
        time.sleep(0.02)
    assert proc.poll() is None, f"stream ended before the kill: {proc.stderr.read()[-2000:]}"
    proc.kill()
    proc.communicate(timeout=60)


def test_killed_again_and_again_then_resumed_equals_one_run(scene, tmp_path):
    """SIGKILL at random frames, three times, each followed by --resume: the run ends with every
    frame once in the trajectory and the recording, and the poses of an uninterrupted run."""
    every = ["--no-panoptic", "--sequential", "--set", "pipeline.checkpoint_every=3"]  # sequential: repeatable
    assert main(["stream", str(scene), "--out", str(tmp_path / "whole"), *every, *FAST]) == 0
    _, whole = read_tum_trajectory(tmp_path / "whole" / "trajectory.txt")
    run_dir, rng = tmp_path / "r", np.random.default_rng(5)  # kills after 2 (before the first checkpoint), 8, 10
    kills = np.sort(rng.choice(np.arange(2, 13), size=3, replace=False))
    for i, at in enumerate(kills):
        _stream_until(scene, run_dir, int(at), *(["--resume"] if i else ["--out"]), str(run_dir), *every)
    assert main(["stream", str(scene), "--resume", str(run_dir), *every, *FAST]) == 0
    stamps, poses = read_tum_trajectory(run_dir / "trajectory.txt")
    assert np.array_equal(stamps, np.arange(14))
    with open_scene(scene) as sc:
        gt = np.array([f.pose_gt[:3, 3] for f in sc])
    ate_whole, ate = ate_rmse(whole[:, :3, 3], gt), ate_rmse(poses[:, :3, 3], gt)
    print(f"kills after {kills} frames: ATE {ate * 100:.2f} cm, uninterrupted {ate_whole * 100:.2f} cm")
    assert ate < ate_whole + 0.005
    ok, out = verify_rrd(run_dir / "recording.rrd")
    assert ok, out
    rrd = RrdContents(run_dir / "recording.rrd")
    logged = rrd.rows["world/camera"]["Transform3D:translation"]
    assert sorted(logged) == list(range(14)) and all(len(v) == 1 for v in logged.values()), {
        k: len(v) for k, v in logged.items()
    }
    assert not list(run_dir.glob("recording.part*.rrd"))


def test_failing_stage_exits_nonzero_with_outputs(scene, tmp_path, capsys):
    run_dir = tmp_path / "r"
    rc = main(
        [
            "stream",
            str(scene),
            "--out",
            str(run_dir),
            "--max-frames",
            "6",
            "--set",
            "pipeline.fail_at=tracking:3",
            *FAST,
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "stage tracking failed at frame 3" in err and str(run_dir) in err
    assert 1 <= _frames_in(run_dir) <= 3
    ok, out = verify_rrd(run_dir / "recording.rrd")
    assert ok, out
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "failed"


def test_mcap_and_eval(scene, tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    run_dir, bag = tmp_path / "r", tmp_path / "run.mcap"
    n = 5
    assert (
        main(
            [
                "stream",
                str(scene),
                "--out",
                str(run_dir),
                "--max-frames",
                str(n),
                "--mcap",
                str(bag),
                "--eval",
                "--eval-every",
                "2",
                "--sequential",
                *FAST,
            ]
        )
        == 0
    )
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "complete" and metrics["sequential"] is True
    assert sum(metrics["tracking_starts"].values()) == n - 1  # every frame but the first was tracked
    ev = metrics["eval"]
    assert ev["frames"] == 3 and ev["ate_rmse_cm"] < 5.0 and ev["psnr"] > 10 and "pq" in ev
    assert sorted(p.name for p in (run_dir / "renders").glob("*.png")) == sorted(
        f"frame{i:06d}{ext}" for i in (0, 2, 4) for ext in (".png", ".depth.png")
    )
    assert sorted(p.name for p in (run_dir / "panoptic").glob("*.png")) == [f"frame{i:06d}.png" for i in (0, 2, 4)]
    assert (run_dir / "map.ply").is_file() and (run_dir / "config.toml").is_file()

    with open(bag, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        counts, first = Counter(), {}
        for schema, channel, message, proto in reader.iter_decoded_messages():
            counts[channel.topic, schema.name] += 1
            first.setdefault(channel.topic, proto)
    assert counts == {
        (t, s): n
        for t, s in [
            ("/camera/color", "foxglove.RawImage"),
            ("/camera/depth", "foxglove.RawImage"),
            ("/camera/render", "foxglove.RawImage"),
            ("/camera/calibration", "foxglove.CameraCalibration"),
            ("/camera/pose", "foxglove.PoseInFrame"),
            ("/tf", "foxglove.FrameTransform"),
        ]
    }
    img = first["/camera/color"]
    assert (img.width, img.height, img.encoding) == (40, 30, "rgb8")
    import cv2

    expect = cv2.imread(str(scene / "results" / "frame000000.jpg"))[..., ::-1]
    got = np.frombuffer(img.data, np.uint8).reshape(30, 40, 3)
    assert np.abs(got.astype(int) - expect).mean() < 1.0
    _, poses = read_tum_trajectory(run_dir / "trajectory.txt")
    p = first["/camera/pose"].pose.position
    assert np.allclose([p.x, p.y, p.z], poses[0][:3, 3], atol=1e-6)
    # panotaichi reads it back as a scene: the run's estimated poses become its poses.
    from panotaichi.io import open_scene

    with open_scene(bag) as s:
        frames = list(s)
    assert len(frames) == n and np.array_equal(frames[0].color, got)
    assert np.allclose(np.array([f.pose_gt for f in frames]), poses, atol=1e-6)
    info = subprocess.run([*rerun_cli(), "mcap", "info", str(bag)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert "/camera/color" in info.stdout + info.stderr


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit):
        main(["stream", "--help"])
    out = capsys.readouterr().out
    for opt in (
        "--out",
        "--resume",
        "--gt-poses",
        "--no-panoptic",
        "--sequential",
        "--spawn",
        "--connect",
        "--mcap",
        "--eval",
        "--eval-every",
        "--config",
        "--set",
        "--arch",
        "--max-frames",
        "--size",
    ):
        assert opt in out, opt


def test_missing_scene_is_one_line_error(tmp_path, capsys):
    assert main(["stream", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    assert "scene not found" in capsys.readouterr().err


def test_options_map_to_config(scene, tmp_path):
    from panotaichi.cli import build_parser
    from panotaichi.commands.stream import build_config
    from panotaichi.config import PRESETS

    args = build_parser().parse_args(
        [
            "stream",
            str(scene),
            "--gt-poses",
            "--no-panoptic",
            "--sequential",
            "--connect",
            "--mcap",
            "x.mcap",
            "--eval-every",
            "3",
            "--size",
            "32x24",
            "--set",
            "pipeline.queue_size=5",
        ]
    )
    cfg = build_config(args)
    assert cfg.tracking.use_gt_poses and not cfg.panoptic.enabled and cfg.pipeline.sequential
    assert cfg.record.connect == "127.0.0.1:9876" and cfg.record.mcap == "x.mcap" and cfg.eval.eval_every == 3
    assert cfg.reader.size == "32x24" and cfg.pipeline.queue_size == 5
    assert cfg.mapping.iterations == PRESETS["replica"]["mapping"]["iterations"]  # the detected layout's preset


def test_cpu_budget_below_config_and_options(tmp_path):
    """The CPU budget caps the width and the iterations; --size, --config and --set still win."""
    from panotaichi.cli import build_parser
    from panotaichi.commands.stream import build_config
    from panotaichi.io import open_scene

    wide = tiny_scene(tmp_path / "wide", frames=2, size="640x480")
    parse = build_parser().parse_args
    cpu = build_config(parse(["stream", str(wide)]), budget="cpu")
    assert (cpu.tracking.iterations, cpu.mapping.iterations, cpu.record.renders_every) == (2, 8, 5)
    assert cpu.tracking.init == "odometry" and cpu.tracking.lr_translation == 2e-4
    assert cpu.tracking.odometry_anchor_every == 5
    with open_scene(wide, cpu.reader) as s:
        assert (s.intrinsics.width, s.intrinsics.height) == (320, 240)
    paper = build_config(parse(["stream", str(wide)]), budget="paper")
    assert paper.tracking.iterations == 40 and paper.reader.max_width == 0
    (tmp_path / "mine.toml").write_text("[tracking]\niterations = 25\n")
    mine = build_config(
        parse(
            [
                "stream",
                str(wide),
                "--config",
                str(tmp_path / "mine.toml"),
                "--size",
                "160x120",
                "--set",
                "mapping.iterations=3",
            ]
        ),
        budget="cpu",
    )
    assert (mine.tracking.iterations, mine.mapping.iterations) == (25, 3)
    with open_scene(wide, mine.reader) as s:
        assert (s.intrinsics.width, s.intrinsics.height) == (160, 120)
    from tests.helpers.scene_files import make_frames, write_7scenes

    seven = write_7scenes(tmp_path / "seven", make_frames(2))
    real = build_config(parse(["stream", str(seven)]), budget="cpu")  # sensor data: more tracking, led by depth
    assert (real.tracking.iterations, real.tracking.color_weight, real.mapping.iterations) == (20, 0.1, 8)
    assert real.tracking.init == "velocity" and real.tracking.lr_rotation == 2e-3  # the preset's steps


def test_stream_says_which_budget_it_chose(scene, tmp_path, capsys):
    assert main(["stream", str(scene), "--out", str(tmp_path / "r"), "--max-frames", "2", "--no-panoptic", *FAST]) == 0
    err = capsys.readouterr().err
    said = "budget cpu (chosen for the CPU): 40x30 frames, 4 tracking (from RGB-D odometry) / 4 mapping iterations"
    assert said in err
    assert "--budget paper" in err
    assert (
        main(
            [
                "stream",
                str(scene),
                "--out",
                str(tmp_path / "p"),
                "--max-frames",
                "2",
                "--no-panoptic",
                "--budget",
                "paper",
                *FAST,
            ]
        )
        == 0
    )
    assert "budget paper (asked for)" in capsys.readouterr().err
    saved = (tmp_path / "r" / "config.toml").read_text()
    assert "renders_every = 1" in saved and "max_width = 320" in saved  # --set over the budget's 5


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_over(scene, tmp_path, capsys):
    run_dir = tmp_path / "r"
    assert main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "3", "--no-panoptic", *FAST]) == 0
    # What a SIGKILL before the first checkpoint leaves: the config, a cut recording, no checkpoint.
    (run_dir / "checkpoint.pt").unlink()
    rrd = run_dir / "recording.rrd"
    rrd.write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])
    assert main(["stream", str(scene), "--out", str(run_dir), *FAST]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert main(["stream", str(scene), "--resume", str(run_dir), "--max-frames", "4", *FAST]) == 0
    assert "starting it over from frame 0" in capsys.readouterr().err
    assert _frames_in(run_dir) == 4 and (run_dir / "checkpoint.pt").is_file()
    assert rerun_bindings.check_for_rrd_footer(str(rrd)) and sorted(RrdContents(rrd).poses()) == list(range(4))


def test_force_starts_a_run_over_and_leaves_other_files(scene, tmp_path, capsys):
    run_dir = tmp_path / "r"
    assert main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "3", "--no-panoptic", *FAST]) == 0
    (run_dir / "checkpoint.pt").unlink()  # as a kill before the first checkpoint leaves it
    (run_dir / "notes.txt").write_text("mine")
    assert main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "2", "--no-panoptic", *FAST]) == 2
    assert "--force to start it over" in capsys.readouterr().err
    assert main(["stream", str(scene), "--resume", str(run_dir), "--force", *FAST]) == 2
    assert (
        main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "2", "--no-panoptic", "--force", *FAST]) == 0
    )
    assert _frames_in(run_dir) == 2 and (run_dir / "notes.txt").read_text() == "mine"
    assert sorted(RrdContents(run_dir / "recording.rrd").poses()) == [0, 1]
    assert len(list((run_dir / "renders").glob("*"))) == 2 * 2  # the first run's third frame is gone


@pytest.mark.parametrize("threads, said", [(1, "1 CPU thread"), (2, "2 CPU threads")])
def test_backend_line_counts_the_threads_taichi_was_given(threads, said):
    code = f"from panotaichi import backend; print(backend.init(arch='cpu', threads={threads}).device)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1].split(",")[0] == said


def test_arch_without_such_a_device_is_one_line(scene, tmp_path):
    from taichi.lang.misc import is_arch_supported
    import taichi as ti

    if is_arch_supported(ti.cuda):
        pytest.skip("this machine has a CUDA device")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "panotaichi",
            "stream",
            str(scene),
            "--out",
            str(tmp_path / "r"),
            "--arch",
            "cuda",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1] == (
        "panotaichi stream: error: --arch cuda: Taichi found no cuda device "
        "on this machine (it would run on cpu); use --arch auto or --arch cpu"
    )


def test_unwritable_outputs_are_one_line_errors(scene, tmp_path, capsys):
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    for args, said in (
        (["--out", str(a_file)], "is a file, not a run folder"),
        (["--out", "/proc/panotaichi/run"], "cannot create the run folder"),
        (["--out", str(tmp_path / "r"), "--mcap", "/proc/panotaichi.mcap"], "--mcap: cannot write here"),
        (["--out", str(tmp_path / "r"), "--mcap", str(tmp_path)], "--mcap: is a folder"),
    ):
        assert main(["stream", str(scene), *args, *FAST]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert said in err[-1] and err[-1].startswith("panotaichi stream: error:")
    assert not (tmp_path / "r").exists()


def test_resume_or_eval_with_another_scene_is_caught(scene, tmp_path, capsys, caplog):
    other = tiny_scene(tmp_path / "other", frames=14, size="40x30", seed=3)  # same names and camera
    run_dir = tmp_path / "r"
    assert main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "3", "--no-panoptic", *FAST]) == 0
    record = json.loads((run_dir / "scene.json").read_text())
    assert record["layout"] == "replica" and record["frames"] == 14 and record["path"] == str(scene.resolve())
    capsys.readouterr()
    assert main(["stream", str(other), "--resume", str(run_dir), *FAST]) == 2
    err = capsys.readouterr().err
    assert "--resume: this run was made on" in err and "first_depth_sha1" in err
    assert _frames_in(run_dir) == 3  # nothing appended
    copy = tmp_path / "copy"
    shutil.copytree(scene, copy)  # the same scene elsewhere is the same scene
    assert main(["eval", str(run_dir), str(copy)]) == 0 and "different scenes" not in caplog.text
    assert main(["eval", str(run_dir), str(other)]) == 0
    assert "its scores compare two different scenes" in caplog.text


@pytest.fixture
def tiny_disk(tmp_path):
    """A 400 kB file system (tmpfs; needs root, as CI has)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (not root?)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.parametrize("frames", [2, 10])
def test_full_disk_is_reported_not_hidden(scene, tiny_disk, frames):
    """2 frames fill the disk while the run folder is finished, 10 while frames are recorded.
    The command runs in a process of its own, as a user's does: rerun's file sink can hang on
    the full disk, and the process must still exit (rerun's exit handlers skipped, cli.entry)."""
    run_dir = tiny_disk / "run"
    cmd = [sys.executable, "-m", "panotaichi", "stream", str(scene), "--out", str(run_dir)]
    cmd += ["--max-frames", str(frames), "--size", "160x120", "--no-panoptic", *FAST]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    err = done.stderr
    assert done.returncode == 1, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("panotaichi stream: error:") and "the disk is full" in last and "--resume" in last
    assert "is complete" not in err
    assert not list(run_dir.glob("*.tmp")) and not list(run_dir.glob("*/*.tmp"))
    if (run_dir / "metrics.json").exists():  # written whole or not at all
        json.loads((run_dir / "metrics.json").read_text())


def test_resume_of_a_complete_run_keeps_its_metrics(scene, tmp_path, capsys):
    run_dir = tmp_path / "r"
    assert main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "3", "--no-panoptic", *FAST]) == 0
    before = (run_dir / "metrics.json").read_text()
    assert main(["stream", str(scene), "--resume", str(run_dir), *FAST]) == 2
    assert "the run is complete already (3 frames): nothing to resume" in capsys.readouterr().err
    assert (run_dir / "metrics.json").read_text() == before


def test_resume_after_a_kill_in_the_final_outputs_writes_them(scene, tmp_path, capsys):
    """The checkpoint holds every frame but the run died writing its outputs: --resume finishes it."""
    run_dir = tmp_path / "r"
    assert main(["stream", str(scene), "--out", str(run_dir), "--max-frames", "3", "--no-panoptic", *FAST]) == 0
    (run_dir / "metrics.json").unlink()
    (run_dir / "map.ply").unlink()
    shutil.rmtree(run_dir / "renders")
    assert main(["stream", str(scene), "--resume", str(run_dir), *FAST]) == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "complete" and metrics["frames"] == 3 and metrics["frames_this_session"] == 0
    assert (run_dir / "map.ply").is_file() and len(list((run_dir / "renders").glob("*"))) > 0
    assert has_footer(run_dir / "recording.rrd")


def test_no_panoptic_does_not_read_the_labels(scene, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(scene, broken)
    (broken / "panoptic_pred" / "panoptic.json").write_text("{not json")
    assert main(["stream", str(broken), "--out", str(tmp_path / "r"), "--max-frames", "2", "--no-panoptic", *FAST]) == 0
    assert main(["stream", str(broken), "--out", str(tmp_path / "r2"), "--max-frames", "2", *FAST]) == 2


def _broken_pose_late(scene, folder):
    shutil.copytree(scene, folder)
    lines = (folder / "traj.txt").read_text().splitlines()
    lines[11] = " ".join(["7.0"] + lines[11].split()[1:])  # frame 11's rotation, past info's samples
    (folder / "traj.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "make_bad, said",
    [
        (lambda scene, p: p.mkdir(), "no known scene layout"),
        (_broken_pose_late, "line 12: pose is not a rigid transform"),
    ],
)
def test_bad_scene_fails_before_taichi_starts(scene, tmp_path, make_bad, said):
    bad = tmp_path / "bad"
    make_bad(scene, bad)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(
        [sys.executable, "-m", "panotaichi", "stream", str(bad), "--out", str(tmp_path / "r")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert p.returncode == 2 and said in p.stderr
    assert "[Taichi]" not in p.stderr + p.stdout and not (tmp_path / "r").exists()
