"""`panotaichi batch` on a local Ray (2 CPUs): three tiny scenes, one made to fail; then the same
command again, which skips the two complete scenes and resumes the failed one."""

from __future__ import annotations

import csv
import json

import pytest

from panotaichi.cli import main
from panotaichi.geometry import read_tum_trajectory
from tests.test_pipeline_fakes import tiny_scene
from tests.test_stream import FAST

pytest.importorskip("ray", reason="ray is not installed (the batch extra: pip install 'panotaichi[batch]')")
pytest.importorskip("matplotlib", reason="matplotlib is not installed (the batch extra)")


def _rows(out):
    with open(out / "summary.csv") as f:
        return {r["scene"]: r for r in csv.DictReader(f)}


def test_batch_two_complete_one_failed_then_rerun_skips_them(tmp_path, capsys):
    root = tmp_path / "scenes"
    # fail_at=tracking:2 fails the one scene long enough to reach frame 2
    scenes = [tiny_scene(root / "a", frames=2, size="40x30", seed=1),
              tiny_scene(root / "b", frames=2, size="40x30", seed=2),
              tiny_scene(root / "c", frames=3, size="40x30", seed=3)]
    out = tmp_path / "batch"
    argv = ["batch", *map(str, scenes), "--out", str(out), "--cpus-per-run", "1", *FAST,
            "--set", "pipeline.fail_at=tracking:2"]
    assert main(argv) == 1
    cap = capsys.readouterr()
    rows = _rows(out)
    assert list(rows) == ["a", "b", "c", "mean"]
    for name in "ab":
        r = rows[name]
        assert r["status"] == "complete" and r["this_batch"] == "new" and r["frames"] == "2", r
        assert float(r["ate_cm"]) < 10 and float(r["psnr_db"]) > 5 and r["pq"] != "" and r["error"] == ""
        assert float(r["s_per_frame"]) > 0 and float(r["wall_s"]) > 0
        assert json.loads((out / name / "metrics.json").read_text())["eval"]["frames"] == 2
    c = rows["c"]
    assert c["status"] == "failed" and "stage tracking failed at frame 2" in c["error"], c
    assert c["ate_cm"] == ""
    stamps, _ = read_tum_trajectory(out / "c" / "trajectory.txt")  # the run folder keeps what it did
    assert 1 <= len(stamps) <= 2 and (out / "c" / "checkpoint.pt").is_file()
    assert rows["mean"]["status"] == "2 complete"
    assert float(rows["mean"]["ate_cm"]) == pytest.approx((float(rows["a"]["ate_cm"]) + float(rows["b"]["ate_cm"])) / 2)
    md = (out / "summary.md").read_text()
    assert "| **mean of 2 complete** |" in md and "- c (failed): stage tracking failed at frame 2" in md
    assert (out / "summary.png").read_bytes()[:4] == b"\x89PNG"
    assert "a: complete: 2 frames" in cap.err and "c: failed: stage tracking failed at frame 2" in cap.err
    assert "2 of 3 scenes complete" in cap.out

    before = {n: (out / n / "metrics.json").stat().st_mtime_ns for n in "ab"}
    assert main(argv) == 1
    cap = capsys.readouterr()
    assert "2 of 3 scenes complete already, skipped: a, b" in cap.err
    assert {n: (out / n / "metrics.json").stat().st_mtime_ns for n in "ab"} == before
    rows = _rows(out)
    assert [rows[n]["this_batch"] for n in "abc"] == ["skipped", "skipped", "resume"]
    assert rows["a"]["status"] == rows["b"]["status"] == "complete" and rows["a"]["ate_cm"] != ""
    assert rows["c"]["status"] == "failed"
    log = (out / "c" / "stream.log").read_text()
    assert log.count("=== batch") == 2 and "--resume" in log.split("=== batch")[-1]
