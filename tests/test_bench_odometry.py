"""tools/bench_odometry.py: the odometry alone along a synthetic room, chained and to a reference."""

import re
import subprocess
import sys
from pathlib import Path

from panotaichi.config import SynthConfig
from panotaichi.synth.generate import synth_scene

ROOT = Path(__file__).resolve().parents[1]
TOOL = str(ROOT / "tools" / "bench_odometry.py")


def test_chained_and_anchored_rows(tmp_path):
    folder = synth_scene(tmp_path / "room", SynthConfig(seed=3, frames=16, size="128x96"), progress=False)
    cmd = [sys.executable, TOOL, str(folder), "--size", "128x96", "--anchor-every", "1", "4"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    row = r"anchor every (\d+): ATE ([\d.]+) cm, worst step ([\d.]+) cm .* (\d+) refused, (\d+) missed"
    rows = re.findall(row, done.stdout)
    assert [r[0] for r in rows] == ["1", "4"], done.stdout
    for _, ate, worst, _, missed in rows:
        assert float(ate) < 0.2 and float(worst) < 0.2 and missed == "0", done.stdout  # rendered depth: mm-exact
    assert rows[0][3] == "0"  # the previous frame is the reference: nothing to refuse
    assert "16 frames at 128x96" in done.stdout


def test_a_missing_scene_is_one_line(tmp_path):
    cmd = [sys.executable, TOOL, str(tmp_path / "nowhere")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.startswith("bench_odometry:") and "Traceback" not in done.stderr
