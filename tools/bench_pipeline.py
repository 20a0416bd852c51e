"""Threaded against sequential pipeline on one synthetic scene: frames/s and ATE of each.

    .venv/bin/python tools/bench_pipeline.py [--frames 60] [--size 160x120] [--modes threaded,sequential]
                                             [--repeats 3] [--set SECTION.FIELD=VALUE ...] [--json OUT]

Modes: `threaded` (stages in threads, tracking of t+1 overlapping mapping of t), `no-overlap`
(threads, but tracking waits for the previous frame's mapping), `sequential` (one thread).
The scene is the demo's (cached under recordings/); the run settings are the demo's plus --set.
A 3-frame warm-up run compiles the kernels first so that no mode pays for compilation. With
--repeats N the modes take turns N times (T S T S ...: a drift in the machine's speed hits both)
and the table gives each mode's median, with the ratio of medians to the first mode.

    .venv/bin/python tools/bench_pipeline.py --gil-probe

measures whether a Taichi kernel lets other Python threads run meanwhile (it bounds what
threads can overlap on the CPU backend): a thread counting in a loop during a ~2 s kernel,
against the same thread with the kernel idle.
"""

# No `from __future__ import annotations` here: Taichi reads the kernel's annotations as objects.
import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# tools/profile.py would shadow the standard library's profile module (torch imports cProfile).
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "tools"]

from panotaichi import backend  # noqa: E402
from panotaichi.commands.demo import DEMO_SETTINGS, demo_scene  # noqa: E402
from panotaichi.config import apply_overrides, load_config, parse_set  # noqa: E402
from panotaichi.eval.report import evaluate_run  # noqa: E402
from panotaichi.pipeline import run  # noqa: E402

MODES = {
    "threaded": {"pipeline": {"sequential": False, "overlap": True}},
    "no-overlap": {"pipeline": {"sequential": False, "overlap": False}},
    "sequential": {"pipeline": {"sequential": True}},
}


def _median_run(rs: list) -> dict:
    """The run with the median frames/s (the lower middle one of an even count), whole: its ATE
    and stage times belong to it."""
    return sorted(rs, key=lambda r: r["fps"])[(len(rs) - 1) // 2]


def gil_probe() -> str:
    import threading
    import time

    import taichi as ti

    from panotaichi.backend import launch

    out = ti.field(ti.f32, shape=1)

    @ti.kernel
    def busy(n: ti.i32):
        for _ in range(1):  # one serial loop: the outermost loop is the parallel one
            s = 0.0
            for j in range(n):
                s += ti.sin(ti.cast(j, ti.f32))
            out[0] = s

    launch(busy, 10)  # compile
    count, stop = [0], [False]

    def spin():
        while not stop[0]:
            count[0] += 1

    t = threading.Thread(target=spin)
    t.start()
    time.sleep(0.3)
    c0, t0 = count[0], time.perf_counter()
    launch(busy, 60_000_000)
    busy_s, c1 = time.perf_counter() - t0, count[0]
    time.sleep(busy_s)
    c2 = count[0]
    stop[0] = True
    t.join()
    return (
        f"a Python thread counted {c1 - c0} times during a {busy_s:.2f} s Taichi kernel and "
        f"{c2 - c1} times in the same time with no kernel running"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default="threaded,sequential")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--repeats", type=int, default=1, help="runs per mode, taking turns")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--gil-probe", action="store_true", help="only run the GIL probe (see above)")
    args = ap.parse_args()
    if args.gil_probe:
        backend.init(arch=args.arch)
        print(gil_probe())
        return 0
    modes = args.modes.split(",")
    unknown = set(modes) - set(MODES)
    if unknown:
        ap.error(f"unknown modes {sorted(unknown)}; known: {', '.join(MODES)}")
    info = backend.init(arch=args.arch)
    scene = demo_scene(
        ROOT / "recordings" / f"bench-scene-{args.frames}-{args.size}-{args.seed}",
        args.frames,
        args.size,
        args.seed,
        progress=False,
    )
    base = load_config(preset="replica", overrides=parse_set([*DEMO_SETTINGS, *args.set]))
    runs: dict[str, list[dict]] = {mode: [] for mode in modes}
    with tempfile.TemporaryDirectory() as tmp:
        warm = apply_overrides(base, {"reader": {"max_frames": 3}})
        run(scene, warm, Path(tmp) / "warmup", progress=False)
        for rep in range(max(1, args.repeats)):
            for mode in modes:
                cfg = apply_overrides(base, MODES[mode])
                out = Path(tmp) / f"{mode}-{rep}"
                m = run(scene, cfg, out, progress=True)
                ev = evaluate_run(out, scene, cfg.reader, cfg.eval, progress=False)
                runs[mode].append(
                    {
                        "fps": m["fps"],
                        "seconds": m["seconds"],
                        "frames": m["frames"],
                        "ate_rmse_cm": ev.get("ate_rmse_cm"),
                        "psnr": ev.get("psnr"),
                        "pq": ev.get("pq"),
                        "miou": ev.get("miou"),
                        "seconds_per_frame": m["seconds_per_frame"],
                    }
                )
    med = {mode: _median_run(rs) for mode, rs in runs.items()}
    print(
        f"\n{args.frames} frames at {args.size}, Taichi on {info.arch} ({info.device}); settings: "
        f"{' '.join([*DEMO_SETTINGS, *args.set])}; median of {max(1, args.repeats)} run(s) per mode"
    )
    print(
        f"{'mode':<12}{'frames/s':>10}{'x first':>9}{'ATE cm':>9}{'PSNR':>8}{'PQ':>8}{'mIoU':>8}"
        f"   frames/s of each run; s/frame per stage (median run)"
    )
    first = med[modes[0]]["fps"]
    for mode, r in med.items():
        stages = " ".join(f"{k}={v:.2f}" for k, v in r["seconds_per_frame"].items())
        each = ",".join(f"{x['fps']:.3f}" for x in runs[mode])
        fmt = lambda v, f: format(v, f) if v is not None else "-"  # noqa: E731
        print(
            f"{mode:<12}{r['fps']:>10.3f}{r['fps'] / first:>9.3f}{fmt(r['ate_rmse_cm'], '>9.2f')}"
            f"{fmt(r['psnr'], '>8.2f')}{fmt(r['pq'], '>8.2f')}{fmt(r['miou'], '>8.2f')}   {each}; {stages}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"median": med, "runs": runs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
