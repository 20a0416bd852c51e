"""tools/bench_mapping.py: mapping calls timed on a finished run's map and its last frames."""

import re
import subprocess
import sys
from pathlib import Path

from panotaichi.config import SynthConfig
from panotaichi.synth.generate import synth_scene

ROOT = Path(__file__).resolve().parents[1]
TOOL = str(ROOT / "tools" / "bench_mapping.py")


def test_bench_mapping_times_the_runs_map_and_says_what_is_missing(tmp_path):
    scene = synth_scene(tmp_path / "scene", SynthConfig(seed=0, frames=5, size="64x48"), progress=False)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "panotaichi", "stream", str(scene), "--out", str(run), "--no-progress"]
    cmd += ["--no-panoptic", "--set", "mapping.iterations=4", "--set", "pipeline.sequential=true"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    done = subprocess.run(
        [sys.executable, TOOL, str(run), str(scene), "--size", "64x48", "--window", "3", "--calls", "2"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    line = re.search(r"mapping: ([\d.]+) ([\d.]+) s/call, median [\d.]+ \(8 iterations, (\d+) Gaussians", done.stdout)
    assert line and float(line[1]) > 0 and int(line[3]) > 0, done.stdout
    assert "window of 3" in done.stdout
    missing = subprocess.run([sys.executable, TOOL, str(tmp_path / "none"), str(scene)], capture_output=True, text=True)
    assert missing.returncode == 1 and missing.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "Traceback" not in missing.stderr
