"""A long `panotaichi stream` run with its resident memory sampled as it goes: does anything grow
besides the map?

    .venv/bin/python tools/soak.py [--frames 1000] [--size 160x120] [--every 50] [--json OUT]
                                   [--census] [-- STREAM OPTIONS ...]

A synthetic scene of --frames frames (made once, cached under recordings/) is streamed by a
subprocess; every --every frames (read off RUN/trajectory.txt) the process's VmRSS is read from
/proc. The run's checkpoints give the map's own size at the same moments (Gaussians, keyframe
views), so the table shows RSS next to what the map explains. Options after `--` go to
`stream` (default: --config configs/cpu-fast.toml).

--census adds, at each sample, what the process itself says of its memory (`tools/soak_census.py`:
glibc's heap in use and held free, RSS after `malloc_trim`, live Python objects and tensors), to
tell something kept per frame from an allocator holding freed memory. Environment variables such
as MALLOC_ARENA_MAX pass through to the run.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def map_mb(run_dir: Path) -> tuple[int, int, float] | None:
    """(Gaussians, keyframes, MB of their tensors) in the run's latest checkpoint."""
    import torch

    path = run_dir / "checkpoint.pt"
    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # being replaced right now
        return None
    core = ck["core"]

    def size(x) -> int:
        if isinstance(x, torch.Tensor):
            return x.numel() * x.element_size()
        if isinstance(x, dict):
            return sum(size(v) for v in x.values())
        if isinstance(x, (list, tuple)):
            return sum(size(v) for v in x)
        return 0

    n = len(next(iter(core["map"]["fields"].values())))
    lifter = size(ck.get("lifter") or {})
    return n, len(core["keyframes"]), (size(core["map"]) + size(core["keyframes"]) + lifter) / 2**20


def make_scene(frames: int, size: str) -> Path:
    scene = ROOT / "recordings" / f"soak-scene-{frames}-{size}"
    if not (scene / "traj.txt").is_file():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "panotaichi",
                "synth",
                str(scene),
                "--frames",
                str(frames),
                "--size",
                size,
                "--overwrite",
            ],
            check=True,
            cwd=ROOT,
        )
    return scene


def census_env(tmp: Path) -> dict:
    """Environment for a `stream` that answers census requests in tmp/census."""
    (tmp / "census").mkdir()
    (tmp / "site").mkdir()
    # loaded by its path: tools/ on sys.path would shadow the standard library's `profile`
    (tmp / "site" / "sitecustomize.py").write_text(
        "import importlib.util\n"
        f"spec = importlib.util.spec_from_file_location('soak_census', {str(ROOT / 'tools' / 'soak_census.py')!r})\n"
        "module = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(module)\n"
        "module.start()\n"
    )
    path = os.pathsep.join([str(tmp / "site"), str(ROOT)])
    return {"PYTHONPATH": path, "SOAK_CENSUS_DIR": str(tmp / "census")}


def ask_census(folder: Path, frames: int, proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    (folder / f"ask-{frames}").touch()
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        log = folder / "census.jsonl"
        for line in log.read_text().splitlines() if log.is_file() else []:
            row = json.loads(line)
            if row["ask"] == str(frames):
                return {k: v for k, v in row.items() if k not in ("ask", "time")}
        time.sleep(0.5)
    return {}


CENSUS_COLUMNS = ("rss_trimmed_mb", "heap_used_mb", "heap_free_mb", "py_objects", "tensors", "tensor_mb")


def main() -> int:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else ["--config", str(ROOT / "configs" / "cpu-fast.toml")]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("--json", default=None)
    ap.add_argument("--census", action="store_true", help="ask the run for its own memory census at each sample")
    args = ap.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    scene = make_scene(args.frames, args.size)
    samples = []
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        cmd = [
            sys.executable,
            "-m",
            "panotaichi",
            "stream",
            str(scene),
            "--out",
            str(run_dir),
            "--no-progress",
            "--set",
            f"pipeline.checkpoint_every={args.every}",
            *extra,
        ]
        env = census_env(Path(tmp)) if args.census else {"PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, **env))
        traj, target, t0 = run_dir / "trajectory.txt", args.every, time.time()
        head = f"{'frames':>7} {'seconds':>8} {'RSS MB':>8} {'Gaussians':>10} {'keyframes':>10} {'map MB':>8}"
        print(head + ("".join(f" {c:>14}" for c in CENSUS_COLUMNS) if args.census else ""))
        while proc.poll() is None:
            done = traj.read_text().count("\n") if traj.is_file() else 0
            if done >= target:
                time.sleep(1.0)  # the checkpoint of this frame is written once every stage is done with it
                rss, m = rss_mb(proc.pid), map_mb(run_dir)
                row = {
                    "frames": done,
                    "seconds": round(time.time() - t0, 1),
                    "rss_mb": rss,
                    "gaussians": m and m[0],
                    "keyframes": m and m[1],
                    "map_mb": m and round(m[2], 1),
                }
                if args.census:
                    row.update(ask_census(Path(tmp) / "census", done, proc))
                samples.append(row)
                line = (
                    f"{done:>7} {row['seconds']:>8} {rss or 0:>8.0f} {row['gaussians'] or 0:>10} "
                    f"{row['keyframes'] or 0:>10} {row['map_mb'] or 0:>8.1f}"
                )
                print(line + "".join(f" {row.get(c, '-'):>14}" for c in CENSUS_COLUMNS if args.census), flush=True)
                target += args.every
            time.sleep(0.2)
        metrics = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").is_file() else {}
    if len(samples) >= 3:
        first, last = samples[1], samples[-1]  # the first sample still holds start-up
        grow_rss = (last["rss_mb"] or 0) - (first["rss_mb"] or 0)
        grow_map = (last["map_mb"] or 0) - (first["map_mb"] or 0)
        print(f"from {first['frames']} to {last['frames']} frames: RSS +{grow_rss:.0f} MB, map +{grow_map:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": cmd, "samples": samples, "metrics": metrics}, indent=2))
    return proc.returncode


if __name__ == "__main__":
    raise SystemExit(main())
