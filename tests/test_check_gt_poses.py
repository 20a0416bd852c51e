"""tools/check_gt_poses.py: ground-truth steps that the scene's own depth does not support."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.conftest import require_shared

ROOT = Path(__file__).resolve().parents[1]
TOOL = str(ROOT / "tools" / "check_gt_poses.py")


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


def test_a_missing_scene_is_one_line(tmp_path):
    cmd = [sys.executable, TOOL, str(tmp_path / "nowhere")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "scene not found" in done.stderr and "Traceback" not in done.stderr
