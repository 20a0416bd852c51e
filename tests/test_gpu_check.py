"""tools/gpu_check.py and what it relies on: the core runs without the packages the GPU machine
lacks, the comparison and summary pieces, a part that fails or runs out of time, a short dry run."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import tool_module

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "gpu_check.py"


# Run in a fresh interpreter: import the kernels, the SLAM core, the map and the lifting stage with
# rerun, open3d, mcap and cv2 failing to import, then render, track, map and lift two frames.
CORE_WITHOUT_EXTRAS = r"""
import importlib.util, sys
spec = importlib.util.spec_from_file_location("gpu_check", sys.argv[1])
tool = sys.modules["gpu_check"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tool)
blocked = tool.ABSENT + ("cv2",)
tool.block_imports(blocked)

import numpy as np
import torch

from panotaichi import backend
backend.init(arch="cpu", threads=1)
from panotaichi.config import Config, apply_overrides
from panotaichi.kernels import render
from panotaichi.map import GaussianMap
from panotaichi.panoptic import PanopticLifter
from panotaichi.slam import SlamCore
from panotaichi.stl import SpatialTemporalLifting
from panotaichi.types import Category, Frame, Intrinsics, PanopticLabels, Segment

w, h = 48, 36
intr = Intrinsics(40.0, 40.0, (w - 1) / 2, (h - 1) / 2, w, h)
cats = {1: Category(1, "wall", False), 5: Category(5, "table", True)}
v, u = np.mgrid[:h, :w]
box = (abs(u - w / 2) < 9) & (abs(v - h / 2) < 7)
depth = np.where(box, 1.5, 2.0).astype(np.float32)
color = np.stack([u * 5 % 256, v * 7 % 256, np.where(box, 200, 40)], -1).astype(np.uint8)
ids = np.where(box, 2, 1).astype(np.int32)
labels = PanopticLabels(ids, {1: Segment(1, 1), 2: Segment(2, 5)}, cats)
frames = []
for i in range(2):
    pose = np.eye(4)
    pose[0, 3] = 0.01 * i
    frames.append(Frame(i, i, float(i), f"f{i}", color, depth, intr, pose_gt=pose, pseudo_labels=labels))

fast = {"tracking": {"iterations": 3}, "mapping": {"iterations": 2}}
cfg = apply_overrides(Config(), {**fast, "panoptic": {"iterations": 2, "warmup_iterations": 2}})
core = SlamCore(cfg, intr)
lifter = PanopticLifter(cfg, intr, cats, core.gmap)
for f in frames:
    tr = core.track(f)
    mp = core.map(f, tr.pose)
    lf = lifter.lift(mp.window)
assert tr.iterations > 0 and mp.iterations > 0 and lf.iterations > 0
out = core.render(tr.pose, layers="color")
assert float(out.alpha.max()) > 0.5
pan, segments = lifter.render_panoptic(tr.pose)
assert pan.shape == (h, w)
bad = sorted(m for m in sys.modules if m.split(".")[0] in blocked)
assert not bad, bad
print("core ok:", mp.n_gaussians, "Gaussians,", len(segments), "segments")
"""


def test_core_runs_without_rerun_open3d_mcap_and_cv2():
    q = subprocess.run(
        [sys.executable, "-c", CORE_WITHOUT_EXTRAS, str(TOOL)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert q.returncode == 0, q.stdout[-2000:] + q.stderr[-4000:]
    assert "core ok:" in q.stdout


def test_blocked_imports_fail_and_others_do_not():
    code = (
        "import importlib.util, sys\n"
        "spec = importlib.util.spec_from_file_location('gpu_check', sys.argv[1])\n"
        "tool = sys.modules['gpu_check'] = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(tool)\n"
        "tool.block_imports(tool.ABSENT)\n"
        "import json, numpy\n"
        "for name in ('rerun', 'open3d.geometry', 'mcap.writer'):\n"
        "    try:\n"
        "        __import__(name)\n"
        "    except ImportError as e:\n"
        "        assert 'GPU machine' in str(e)\n"
        "    else:\n"
        "        raise SystemExit(name + ' imported')\n"
        "print(tool.installed('rerun'))\n"
    )
    q = subprocess.run([sys.executable, "-c", code, str(TOOL)], capture_output=True, text=True, timeout=120)
    assert q.returncode == 0, q.stderr[-3000:]


def test_compare_against_the_twin_and_the_cpu():
    tool = tool_module("gpu_check")
    rng = np.random.default_rng(0)
    twin = {"color": rng.random((4, 5, 3)).astype(np.float32), "grad_means_cam": rng.random((7, 3))}
    ref = {f"twin/{k}": v for k, v in twin.items()}
    ref.update({f"per_pixel/{k}": v + 1e-6 for k, v in twin.items()})
    dut = {f"per_pixel/{k}": v.copy() for k, v in twin.items()}
    dut["per_pixel/grad_means_cam"][0, 0] += 0.5  # a gradient far off
    res = tool.compare(ref, dut)["per_pixel"]
    assert res["vs_twin_ok"] is False
    assert res["vs_twin"]["color"]["max_abs"] == 0.0
    assert res["vs_twin"]["grad_means_cam"]["max_abs"] == pytest.approx(0.5)
    assert res["vs_cpu"]["color"]["max_abs"] == pytest.approx(1e-6, rel=0.1)
    dut["per_pixel/grad_means_cam"][0, 0] -= 0.5
    assert tool.compare(ref, dut)["per_pixel"]["vs_twin_ok"] is True
    # a gradient the twin has as zero must come out zero; no twin: no verdict
    ref["twin/grad_means_cam"] = np.zeros((7, 3))
    assert tool.compare(ref, dut)["per_pixel"]["vs_twin_ok"] is False
    only_cpu = {k: v for k, v in ref.items() if not k.startswith("twin/")}
    assert tool.compare(only_cpu, dut)["per_pixel"]["vs_twin_ok"] is None
    rows = {"a": {"per_pixel": res}}
    value, where = tool.worst(rows, "vs_twin", grads=True)
    assert value == pytest.approx(0.5) and where == "a per_pixel grad_means_cam"


def test_a_failing_part_and_a_timeout_are_recorded_and_the_run_goes_on(tmp_path):
    tool = tool_module("gpu_check")
    run = tool.Run(tool.DRY, tmp_path, "abc1234", deadline=60)

    def fails(budget):
        raise RuntimeError("no CUDA device")

    def sleeps(budget):
        t0 = time.monotonic()
        codes, timed_out = run.wait([run.spawn([sys.executable, "-c", "import time; time.sleep(30)"])], 1.0)
        assert time.monotonic() - t0 < 10
        return {"status": tool._status(codes, timed_out), "codes": codes}

    run.part("env", fails)
    run.part("kernels", sleeps)
    run.part("slam", lambda budget: {"frames_done": 0})
    saved = json.loads((tmp_path / "gpu_check.json").read_text())
    env, kernels, slam = (saved["parts"][p] for p in ("env", "kernels", "slam"))
    assert env["status"] == "failed" and "RuntimeError: no CUDA device" in env["error"]
    assert kernels["status"] == "timeout" and kernels["codes"] == [None]
    assert slam["status"] == "ok"
    text = (tmp_path / "summary.txt").read_text()
    assert "[failed] env" in text and "no CUDA device" in text and "[timeout] kernels" in text
    late = tool.Run(tool.DRY, tmp_path / "late", "abc1234", deadline=0)
    (tmp_path / "late").mkdir()
    assert late.part("env", fails)["status"] == "skipped"


def test_dry_run_env_part_writes_json_and_summary(tmp_path):
    q = subprocess.run(
        [sys.executable, str(TOOL), "--dry-run", "--parts", "env", "--out", str(tmp_path), "--commit", "test"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert q.returncode == 0, q.stdout[-2000:] + q.stderr[-3000:]
    saved = json.loads((tmp_path / "gpu_check.json").read_text())
    env = saved["parts"]["env"]
    assert saved["mode"] == "dry-run" and saved["commit"] == "test"
    assert env["status"] == "ok", env
    assert env["arch"] == "cpu" and env["first_render_max_abs_error"] < 1e-4
    assert "[ok] env" in (tmp_path / "summary.txt").read_text()
    assert (tmp_path / "gpu_check.log").is_file()


@pytest.mark.slow
def test_whole_dry_run(tmp_path):
    """Every part on the CPU (about two minutes on two cores)."""
    q = subprocess.run(
        [sys.executable, str(TOOL), "--dry-run", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert q.returncode == 0, q.stderr[-3000:]
    saved = json.loads((tmp_path / "gpu_check.json").read_text())
    statuses = {name: part["status"] for name, part in saved["parts"].items()}
    assert statuses == {name: "ok" for name in ("env", "kernels", "slam", "profile", "stl", "pytest")}, statuses
    slam = saved["parts"]["slam"]
    assert all(slam["ms_per_iteration"][k] > 0 for k in ("tracking", "mapping", "lifting"))
