"""tools/bench_panoptic.py: training variants are runs of their own, inference variants the
default run's map rendered again; an interrupted invocation picks up where it stopped."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["mapping.iterations=6", "panoptic.warmup_iterations=30", "panoptic.iterations=6", "panoptic.num_regions=16"]


def _bench(out: Path, variants: str, *more: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "tools" / "bench_panoptic.py"), "--out", str(out), "--seeds", "0"]
    cmd += ["--noise", "0.7", "--frames", "6", "--size", "64x48", "--gt-poses", "--sequential", "--eval-every", "2"]
    cmd += ["--variants", variants, *more] + [a for s in QUICK for a in ("--set", s)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)


def test_inference_variants_render_the_default_map_and_runs_resume(tmp_path):
    done = _bench(tmp_path, "any_area,conf08")  # default is run first, though not listed
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((tmp_path / "results.json").read_text())
    ((name, scene),) = results.items()
    assert set(scene) == {"pseudo", "default", "any_area", "conf08"}
    assert scene["default"]["frames"] == scene["conf08"]["frames"] == 3
    assert "seconds" in scene["default"] and "seconds" not in scene["conf08"]  # a render, not a run
    assert list((tmp_path / f"{name}_conf08" / "panoptic").iterdir())
    rows = [line.split("|")[1].strip() for line in done.stdout.splitlines() if line.startswith("| ")]
    assert rows == ["variant", "pseudo", "default", "any_area", "conf08"]

    again = _bench(tmp_path, "default,conf08")  # all done already: nothing runs again
    assert again.returncode == 0 and " ..." not in again.stderr
    assert json.loads((tmp_path / "results.json").read_text()) == results

    report = _bench(tmp_path, "default,paper", "--report")  # paper was never run: an empty row
    assert report.returncode == 0 and " ..." not in report.stderr
    (paper,) = [line.split("|")[2:-1] for line in report.stdout.splitlines() if line.startswith("| paper |")]
    assert [c.strip() for c in paper] == ["-"] * (len(paper) - 1) + ["0"]


def test_bad_input_is_one_line_without_a_traceback(tmp_path):
    """An unknown variant is a usage error; a scene that does not exist an error line."""
    bad = _bench(tmp_path, "default,softest")
    assert bad.returncode == 2 and "unknown variant(s) ['softest']" in bad.stderr
    missing = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools" / "bench_panoptic.py"),
            "--out",
            str(tmp_path),
            "--scene",
            str(tmp_path / "none"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert missing.returncode == 1 and "Traceback" not in missing.stderr
    assert missing.stderr.strip().splitlines()[-1].startswith("error: ")
