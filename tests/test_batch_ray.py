"""`panotaichi batch` on a local Ray (2 CPUs): three tiny scenes, one made to fail; then the same
command again, which skips the two complete scenes and resumes the failed one."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from panotaichi.cli import main
from panotaichi.geometry import read_tum_trajectory
from tests.conftest import ROOT
from tests.helpers.fakes import tiny_scene
from tests.helpers import FAST

pytest.importorskip("ray", reason="ray is not installed (the batch extra: pip install 'panotaichi[batch]')")
pytest.importorskip("matplotlib", reason="matplotlib is not installed (the batch extra)")


def _rows(out):
    with open(out / "summary.csv") as f:
        return {r["scene"]: r for r in csv.DictReader(f)}


def test_batch_two_complete_one_failed_then_rerun_skips_them(tmp_path, capsys):
    root = tmp_path / "scenes"
    # fail_at=tracking:2 fails the one scene long enough to reach frame 2
    scenes = [
        tiny_scene(root / "a", frames=2, size="40x30", seed=1),
        tiny_scene(root / "b", frames=2, size="40x30", seed=2),
        tiny_scene(root / "c", frames=3, size="40x30", seed=3),
    ]
    out = tmp_path / "batch"
    argv = [
        "batch",
        *map(str, scenes),
        "--out",
        str(out),
        "--cpus-per-run",
        "1",
        *FAST,
        "--set",
        "pipeline.fail_at=tracking:2",
    ]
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
    mean_ate = (float(rows["a"]["ate_cm"]) + float(rows["b"]["ate_cm"])) / 2
    assert float(rows["mean"]["ate_cm"]) == pytest.approx(mean_ate, abs=5e-7)  # the mean row has 6 decimals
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


@pytest.mark.slow
@pytest.mark.parametrize("sig, said", [(signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated (SIGTERM)")])
def test_stopped_batch_writes_checkpoints_then_resumes(tmp_path, sig, said):
    """Ctrl-C to the batch's process group (a terminal's) or SIGTERM to the batch: every running
    stream stops with its checkpoint, the batch exits 130 saying what finished; the same command
    then resumes both scenes to the end."""
    scenes = [tiny_scene(tmp_path / f"s{i}", frames=30, size="40x30", seed=i) for i in (1, 2)]
    out = tmp_path / "batch"
    argv = [sys.executable, "-m", "panotaichi", "batch", *map(str, scenes), "--out", str(out), *FAST]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        trajs = [out / f"s{i}" / "trajectory.txt" for i in (1, 2)]
        if any(t.is_file() and len(t.read_text().splitlines()) >= 3 for t in trajs):
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stdout.read()
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    text, _ = proc.communicate(timeout=400)
    assert proc.returncode == 130, text
    assert f"{said}: stopping 2 running scenes" in text and "stopped; finished: none" in text, text
    for i in (1, 2):
        m = json.loads((out / f"s{i}" / "metrics.json").read_text())
        assert m["status"] == "interrupted" and 1 <= m["frames"] < 30, m
        assert (out / f"s{i}" / "checkpoint.pt").is_file()
    assert [r["status"] for r in list(_rows(out).values())[:2]] == ["interrupted", "interrupted"]

    assert main(["batch", *map(str, scenes), "--out", str(out), *FAST]) == 0
    rows = _rows(out)
    assert [(rows[f"s{i}"]["status"], rows[f"s{i}"]["this_batch"], rows[f"s{i}"]["frames"]) for i in (1, 2)] == [
        ("complete", "resume", "30")
    ] * 2
