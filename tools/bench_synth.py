"""Benchmark `panotaichi synth`: wall time of whole runs (median of --runs), then the scores of the
pseudo-labels at that noise level against the ground truth (`eval --labels-only`).

    .venv/bin/python tools/bench_synth.py [--frames 300] [--size 320x240] [--runs 3] [--seed 0] [--noise 1]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from panotaichi.eval.report import evaluate_labels


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=1.0)
    args = ap.parse_args()
    exe = Path(sys.executable).with_name("panotaichi")
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            out = Path(tmp) / f"run{r}"
            t0 = time.perf_counter()
            subprocess.run(
                [
                    str(exe),
                    "synth",
                    str(out),
                    "--seed",
                    str(args.seed),
                    "--frames",
                    str(args.frames),
                    "--size",
                    args.size,
                    "--noise",
                    str(args.noise),
                ],
                check=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            times.append(time.perf_counter() - t0)
            print(f"run {r}: {times[-1]:.1f} s", flush=True)
        print(
            f"synth {args.frames} frames at {args.size}: median {statistics.median(times):.1f} s "
            f"(runs: {', '.join(f'{t:.1f}' for t in times)})"
        )
        s = evaluate_labels(Path(tmp) / "run0", progress=False)
        print(
            f"pseudo-labels at --noise {args.noise}: PQ {s['pq']:.1f} (things {s['pq_th']:.1f}, stuff "
            f"{s['pq_st']:.1f}), SQ {s['sq']:.1f}, RQ {s['rq']:.1f}, mIoU {s['miou']:.1f}, "
            f"scene-level PQ {s['pq_scene']:.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
