"""`panotaichi batch`: the plan, the summary files and bad input without Ray; then three tiny
scenes on a local Ray (tests/test_batch_ray.py)."""

from __future__ import annotations

import csv
import json
import sys

import pytest

from panotaichi.batch import summary
from panotaichi.batch.plan import COMPLETE, NEW, RESUME, read_list, run_names, run_state, unique_scenes
from panotaichi.batch.task import error_line
from panotaichi.cli import main
from tests.helpers.fakes import tiny_scene


def test_list_file_names_and_duplicates(tmp_path):
    lst = tmp_path / "scenes.txt"
    lst.write_text("# office rooms\n/data/a/office0\n\n/data/b/office0   # the same name\n/data/room1\n/data/room1\n")
    paths = read_list(lst)
    assert paths == ["/data/a/office0", "/data/b/office0", "/data/room1", "/data/room1"]
    scenes = unique_scenes(paths)
    assert [str(s) for s in scenes] == ["/data/a/office0", "/data/b/office0", "/data/room1"]
    assert run_names(scenes) == ["a-office0", "b-office0", "room1"]
    with pytest.raises(Exception, match="share the run folder 'x-s'"):
        run_names(unique_scenes(["/1/x/s", "/2/x/s"]))


def test_run_state(tmp_path):
    run = tmp_path / "r"
    assert run_state(run) == NEW
    run.mkdir()
    (run / "stream.log").write_text("started\n")
    assert run_state(run) == NEW  # a log alone is no run
    (run / "scene.json").write_text("{}")
    assert run_state(run) == RESUME
    (run / "metrics.json").write_text(json.dumps({"status": "interrupted"}))
    assert run_state(run) == RESUME
    (run / "metrics.json").write_text(json.dumps({"status": "complete"}))
    assert run_state(run) == COMPLETE


def test_error_line():
    log = (
        "Traceback (most recent call last):\n  ...\nInjectedFailure: pipeline.fail_at=tracking:5\n"
        "panotaichi stream: error: stage tracking failed at frame 5: InjectedFailure: pipeline.fail_at=tracking:5\n"
        "  what was done so far is in /x/r\n"
    )
    assert error_line(log, 1) == "stage tracking failed at frame 5: InjectedFailure: pipeline.fail_at=tracking:5"
    assert (
        error_line("Fatal Python error: Segmentation fault\n", -11)
        == "killed by SIGSEGV: Fatal Python error: Segmentation fault"
    )
    assert error_line("", 3) == "exit code 3"


def _metrics(fps, ate, pq):
    return {
        "status": "complete",
        "frames": 10,
        "fps": fps,
        "eval": {
            "ate_rmse_cm": ate,
            "psnr": 30.0,
            "ssim": 0.9,
            "depth_l1_cm": 1.0,
            "pq": pq,
            "sq": 80.0,
            "rq": 90.0,
            "miou": 70.0,
            "pq_scene": 60.0,
        },
    }


def test_summary_files(tmp_path):
    rows = [
        summary.row("a", "complete", _metrics(0.5, 1.0, 80.0), this_batch="new", wall_s=12.34),
        summary.row(
            "b",
            "failed",
            {"status": "failed", "frames": 3, "fps": 1.0},
            this_batch="new",
            error="stage tracking failed at frame 3",
        ),
        summary.row("c", "complete", _metrics(0.25, 3.0, None), this_batch="skipped"),
    ]
    summary.write_csv(tmp_path / "summary.csv", rows)
    with open(tmp_path / "summary.csv") as f:
        got = list(csv.DictReader(f))
    assert [r["scene"] for r in got] == ["a", "b", "c", "mean"]
    assert got[0]["s_per_frame"] == "2.0" and got[0]["ate_cm"] == "1.0" and got[0]["wall_s"] == "12.3"
    assert got[1]["status"] == "failed" and got[1]["error"] == "stage tracking failed at frame 3"
    assert got[1]["ate_cm"] == "" and got[1]["frames"] == "3"
    mean = got[3]
    # over the complete scenes only; a figure one of them lacks is the mean of the others
    assert mean["status"] == "2 complete" and float(mean["s_per_frame"]) == 3.0 and float(mean["ate_cm"]) == 2.0
    assert float(mean["pq"]) == 80.0 and float(mean["frames"]) == 10

    summary.write_markdown(tmp_path / "summary.md", rows, "t")
    md = (tmp_path / "summary.md").read_text()
    lines = md.splitlines()
    assert lines[0] == "# t"
    assert any(ln.startswith("| a | complete | 10 | 2.00 | 1.00 | 30.00 | 0.9000 |") for ln in lines)
    assert any(ln.startswith("| c | complete (skipped: done before) |") for ln in lines)
    assert any(ln.startswith("| **mean of 2 complete** |  | 10 | 3.00 | 2.00 |") for ln in lines)
    assert "- b (failed): stage tracking failed at frame 3" in md

    pytest.importorskip("matplotlib", reason="summary.png needs matplotlib (the batch extra)")
    summary.write_plot(tmp_path / "summary.png", rows, "t")
    assert (tmp_path / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory):
    return tiny_scene(tmp_path_factory.mktemp("scene") / "s", frames=2, size="40x30")


def test_not_a_scene_refused_before_anything_runs(one_scene, tmp_path, capsys):
    out = tmp_path / "batch"
    (tmp_path / "empty").mkdir()
    rc = main(["batch", str(one_scene), str(tmp_path / "missing"), str(tmp_path / "empty"), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "2 of 3 scenes cannot run, nothing started" in err and "missing: scene not found" in err
    assert "(and 1 more)" in err
    assert not out.exists()


def test_bad_set_refused_at_once(one_scene, tmp_path, capsys):
    rc = main(["batch", str(one_scene), "--out", str(tmp_path / "b"), "--set", "tracking.iterations=-3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "tracking.iterations" in err, err


def test_no_scenes(capsys):
    assert main(["batch"]) == 2
    assert "no scenes" in capsys.readouterr().err


def test_ray_missing_is_one_line(one_scene, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    rc = main(["batch", str(one_scene), "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "pip install 'panotaichi[batch]'" in err, err


def test_cluster_that_does_not_answer(one_scene, tmp_path, capsys):
    pytest.importorskip("ray", reason="ray is not installed (the batch extra: pip install 'panotaichi[batch]')")
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = main(["batch", str(one_scene), "--out", str(tmp_path / "b"), "--ray", f"127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"the Ray cluster at 127.0.0.1:{port} does not answer" in err
