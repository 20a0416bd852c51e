"""tools/check_gt_poses.py: ground-truth steps that the scene's own depth does not support."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from panotaichi.errors import InputError
from panotaichi.geometry import make_pose, write_tum_trajectory
from tests.conftest import require_shared, tool_module

ROOT = Path(__file__).resolve().parents[1]
TOOL = str(ROOT / "tools" / "check_gt_poses.py")


def _turning_path(n: int) -> np.ndarray:
    """n camera-to-world poses along a curve, turning about y: (n,4,4)."""
    out = []
    for i in range(n):
        a = 0.05 * i
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        out.append(make_pose(R, np.array([0.01 * i, 0.002 * i * i, 0.5])))
    return np.array(out)


def test_taking_the_references_step_undoes_a_missed_jump():
    # An estimate equal to the reference but for one step, after which it is off by a rigid move:
    # with the reference's step taken there it is the reference again; elsewhere it is untouched.
    tool = tool_module("check_gt_poses")
    ref = _turning_path(12)
    stamps = np.arange(12, dtype=np.float64)
    off = make_pose(np.eye(3), np.array([0.03, -0.01, 0.02]))
    est = ref.copy()
    est[6:] = off @ ref[6:]

    def step(i):  # the reference's step from frame i to i + 1
        return float(i), float(i + 1), np.linalg.inv(ref[i]) @ ref[i + 1]

    fixed = tool.with_reference_steps(stamps, est, [step(5)])
    np.testing.assert_allclose(fixed, ref, atol=1e-12)
    kept = tool.with_reference_steps(stamps, est, [step(2)])
    np.testing.assert_allclose(kept, est, atol=1e-12)  # that step already agreed
    absent = tool.with_reference_steps(stamps[:6], est[:6], [step(5)])
    np.testing.assert_allclose(absent, est[:6], atol=0)  # the run lacks the later frame


def test_flags_the_redkitchen_glitch_and_only_it():
    # 7-Scenes redkitchen's ground truth moves 3.6 cm from frame 121 to 122 where its neighbours
    # move 0.5-0.9 cm; ICP of the depth images moves 0.7 cm there.
    scene = require_shared("7scenes-redkitchen")
    done = subprocess.run(
        [sys.executable, TOOL, str(scene), "--start", "118", "--max-frames", "8", "--all"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line.split() for line in done.stdout.splitlines() if line[:5].strip().isdigit()]
    table = {int(r[0]): [float(x) for x in r[1:]] for r in rows}
    assert sorted(table) == list(range(119, 126))
    gt_step, icp_step, gt_fit, icp_fit = table[122]
    assert gt_step > 3.0 and icp_step < 1.5 and gt_fit < 0.6 * icp_fit
    others = np.array([table[f] for f in table if f != 122])
    assert (others[:, 2] > 0.8 * others[:, 3]).all() and (others[:, 0] < 1.5).all()
    assert "1 of 7 steps flagged" in done.stdout


def test_a_trajectory_of_other_frames_is_an_input_error():
    tool = tool_module("check_gt_poses")
    ref = _turning_path(4)
    gt = list(zip([0.0, 1.0, 2.0, 3.0], ref))
    with pytest.raises(InputError, match="does not match the frames read"):
        tool.run_ate((np.array([10.0, 11.0]), ref[:2]), gt, [])


def test_run_ate_with_the_glitch_step_taken(tmp_path):
    # A run whose trajectory is the ground truth but for the glitch, where it moves as ICP does
    # (0.7 cm, not 3.6): as scored it has an ATE; with the ground truth's step taken there, none.
    scene = require_shared("7scenes-redkitchen")
    gt = np.array([np.loadtxt(scene / f"frame-{i:06d}.pose.txt") for i in range(118, 126)])
    step = np.linalg.inv(gt[3]) @ gt[4]  # 121 -> 122
    step[:3, 3] *= 0.2
    est = gt.copy()
    est[4:] = gt[3] @ step @ np.linalg.inv(gt[4]) @ gt[4:]
    write_tum_trajectory(tmp_path / "trajectory.txt", np.arange(118, 126, dtype=np.float64), est)
    cmd = [sys.executable, TOOL, str(scene), "--start", "118", "--max-frames", "8", "--run", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    line = done.stdout.strip().splitlines()[-1]
    found = re.search(r"ATE ([0-9.]+) cm; ([0-9.]+) cm with the ground truth's step", line)
    assert found, line
    scored, fixed = float(found[1]), float(found[2])
    assert scored > 0.5 and fixed < 1e-3, line


def test_a_run_without_a_trajectory_is_one_line_before_the_scan(tmp_path):
    scene = require_shared("7scenes-redkitchen")
    cmd = [sys.executable, TOOL, str(scene), "--max-frames", "400", "--run", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)  # the scan takes minutes
    assert done.returncode == 2 and "trajectory file not found" in done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_a_missing_scene_is_one_line(tmp_path):
    cmd = [sys.executable, TOOL, str(tmp_path / "nowhere")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "scene not found" in done.stderr and "Traceback" not in done.stderr
