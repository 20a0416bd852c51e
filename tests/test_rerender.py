"""pipeline/rerender.py: a finished run's checkpoint rendered again gives the run's own panoptic
scores with its own settings, and other scores with other inference settings."""

import subprocess
import sys
from pathlib import Path

import pytest

from panotaichi.config import Config, SynthConfig, apply_overrides
from panotaichi.errors import UserError
from panotaichi.eval.report import evaluate_run
from panotaichi.pipeline.rerender import rerender
from panotaichi.synth.generate import synth_scene

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    scene = synth_scene(tmp_path_factory.mktemp("scene"), SynthConfig(seed=0, frames=6, size="64x48"), progress=False)
    run_dir = tmp_path_factory.mktemp("run") / "r"
    sets = ["mapping.iterations=10", "panoptic.warmup_iterations=60", "panoptic.iterations=10"]
    sets += ["panoptic.num_regions=32", "pipeline.sequential=true", "tracking.use_gt_poses=true"]
    cmd = [sys.executable, "-m", "panotaichi", "stream", str(scene), "--out", str(run_dir), "--no-progress"]
    cmd += ["--budget", "paper"] + [a for s in sets for a in ("--set", s)]
    subprocess.run(cmd, check=True, capture_output=True)  # its own process: no run's threads left in this one
    return scene, run_dir


def test_rerender_with_the_runs_settings_scores_as_the_run(finished_run, tmp_path):
    scene, run_dir = finished_run
    again = rerender(run_dir, scene, tmp_path / "a", every=2)
    own = evaluate_run(
        run_dir, scene, cfg_eval=apply_overrides(Config(), {"eval": {"eval_every": 2}}).eval, progress=False
    )
    assert again["frames"] == 3 and own["pq"] > 0
    for key in ("pq", "pq_th", "pq_st", "miou", "pq_scene"):
        assert again[key] == pytest.approx(own[key], abs=1e-9), key


def test_rerender_applies_inference_overrides(finished_run, tmp_path):
    scene, run_dir = finished_run
    # every region under the whole image is dropped: nothing is left to score as a true positive
    void = rerender(run_dir, scene, tmp_path / "v", every=2, sets=["panoptic.min_area=1.0"])
    assert void["pq"] == 0.0
    with pytest.raises(UserError, match="must not be the run's own"):
        rerender(run_dir, scene, run_dir, every=2)
    assert (run_dir / "panoptic").is_dir()  # the run's own labels are left alone
    with pytest.raises(UserError, match="unknown option"):
        rerender(run_dir, scene, tmp_path / "x", every=2, sets=["panoptic.no_such=1"])


def test_the_command_line_says_what_is_missing_in_one_line(finished_run, tmp_path):
    scene, _ = finished_run
    cmd = [sys.executable, str(ROOT / "tools" / "rerender_panoptic.py"), str(tmp_path / "nowhere"), str(scene)]
    done = subprocess.run(cmd + ["--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr.strip().startswith("error:") and len(done.stderr.strip().splitlines()) == 1
