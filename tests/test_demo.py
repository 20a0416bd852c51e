"""`panotaichi demo` end to end on a very small scene: made once, cached, a real scored run."""

from __future__ import annotations

import json

from panotaichi.cli import main


def test_demo_makes_caches_and_scores(tmp_path, capsys):
    scene = tmp_path / "demo-scene"
    common = [
        "--scene",
        str(scene),
        "--frames",
        "4",
        "--size",
        "40x30",
        "--arch",
        "cpu",
        "--no-progress",
        "--set",
        "tracking.iterations=3",
        "--set",
        "mapping.iterations=3",
        "--set",
        "panoptic.iterations=2",
        "--set",
        "panoptic.warmup_iterations=2",
    ]
    assert main(["demo", "--out", str(tmp_path / "run1"), *common]) == 0
    out = capsys.readouterr()
    assert "making 4 frames" in out.err
    assert "rerun " + str(tmp_path / "run1" / "recording.rrd") in out.out and "ATE RMSE" in out.out
    metrics = json.loads((tmp_path / "run1" / "metrics.json").read_text())
    assert metrics["status"] == "complete" and metrics["frames"] == 4
    assert {"ate_rmse_cm", "psnr", "depth_l1_cm", "pq", "miou"} <= set(metrics["eval"])
    stamp = (scene / "demo.json").stat().st_mtime_ns
    assert main(["demo", "--out", str(tmp_path / "run2"), *common, "--sequential"]) == 0
    assert "(cached)" in capsys.readouterr().err and (scene / "demo.json").stat().st_mtime_ns == stamp
