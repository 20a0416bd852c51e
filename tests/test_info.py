"""`panotaichi info`: the table, --json, reader options, and one-line errors."""

from __future__ import annotations

import json

import pytest

from panotaichi.cli import main
from tests.helpers.scene_files import K, make_frames, write_labels, write_replica


def test_info_json(tmp_path, capsys):
    frames = make_frames(5)
    root = write_replica(tmp_path / "rep", frames)
    write_labels(root, [f"frame{i:06d}" for i in range(5)], sub="panoptic_pred")
    assert main(["info", str(root), "--json", "--stride", "2", "--size", "16x12"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["layout"] == "replica" and d["frames"] == 3 and d["frames_in_scene"] == 5
    assert (d["width"], d["height"]) == (16, 12)
    Ks = K.resized(16, 12)
    assert d["intrinsics"] == {"fx": Ks.fx, "fy": Ks.fy, "cx": Ks.cx, "cy": Ks.cy}
    lo = min(float(f[1].min()) for f in frames)
    hi = max(float(f[1].max()) for f in frames)
    assert lo - 0.01 <= d["depth_range_m"][0] <= d["depth_range_m"][1] <= hi + 0.01
    assert d["poses"] and d["pseudo_labels"] and not d["gt_labels"] and d["categories"] == 2


def test_info_table(tmp_path, capsys):
    root = write_replica(tmp_path / "rep", make_frames(2))
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "layout        replica" in out and "resolution    32x24" in out
    assert "poses         yes" in out and "pseudo-labels no" in out and "categories    none" in out


@pytest.mark.parametrize(
    "make_bad,expect",
    [
        (lambda p: p.mkdir(), "no known scene layout; looked for"),
        (lambda p: None, "scene not found"),
    ],
)
def test_info_user_errors_are_one_line(tmp_path, capsys, make_bad, expect):
    bad = tmp_path / "bad"
    make_bad(bad)
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"panotaichi info: error: {bad}: {expect}")
    assert "Traceback" not in err


def test_info_bad_option(tmp_path, capsys):
    root = write_replica(tmp_path / "rep", make_frames(2))
    assert main(["info", str(root), "--size", "big"]) == 2
    assert "--size 'big': expected WxH" in capsys.readouterr().err


def test_info_on_a_bad_frame(tmp_path, capsys):
    root = write_replica(tmp_path / "rep", make_frames(3))
    (root / "results" / "depth000000.png").write_bytes(b"junk")
    assert main(["info", str(root)]) == 2
    assert (
        capsys.readouterr().err == f"panotaichi info: error: {root / 'results' / 'depth000000.png'}: "
        "depth image does not decode\n"
    )
    assert main(["info", str(root), "--skip-bad-frames", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["depth_range_m"] is not None
