"""Check and time the CUDA backend in one command: kernels against the dense twin and the CPU,
the kernel profile, Spatial-Temporal Lifting, and the SLAM core beside PanoSLAM's figures.

Parts, in this order, each in subprocesses of its own with a time budget; a part that fails or
runs out of time is recorded (with the error's text) and the next one starts:

  env      Python, torch and CUDA, Taichi, the packages the core uses (cv2, scipy, tqdm) and
           the ones it must do without (rerun, open3d, mcap: absent on the GPU machine, and
           made to fail to import in every subprocess here too, so a dry run sees the same)
  kernels  forward and gradients of both layers on the kernel tests' scenes
           (tests/helpers/kernel_scenes.py) and two SLAM-sized views, both kernel paths, against
           the dense twin with the tests' tolerances, and the GPU backend against the CPU backend
           on the same inputs (max abs error of every output and every gradient). Taichi is
           initialised once a process, so each backend runs in its own process and the arrays
           travel in .npz files
  slam     SlamCore tracking + mapping and PanopticLifter lifting on the scene of
           tools/gpu_scene/ (6 synthetic frames at 1200x680, Replica layout) with the paper's
           iteration counts: ms per iteration and per frame beside PanoSLAM's running-time
           table (RTX 4090) and SplaTAM's row in it
  profile  tools/profile.py --json at 320x240, 640x480 and 1200x680 (binning, forward,
           backward, forward+backward), both layers and the tracking case (colour, means only)
  stl      tools/bench_stl.py --json on the same scene at the same sizes
  pytest   tests/test_kernels.py, test_kernels_grad.py, test_binning.py with Taichi on the GPU
           (PANOTAICHI_TEST_ARCH), in the time left

The figures go to OUT/gpu_check.json (rewritten after every part, so a run cut short still
leaves the parts it finished) and OUT/summary.txt; every subprocess's output to
OUT/gpu_check.log as it comes. OUT is --out, else the OUT environment variable. The whole run
keeps to --deadline seconds (480 on the GPU).

Here, in the repository root (the venv's pip reaches the package registry):

    .venv/bin/python tools/gpu_check.py --prepare
        # .whl/: Taichi 1.7.4's cp312 manylinux wheel (56 MB) with dill and colorama;
        # tools/gpu_scene/: the scene (4.2 MB, made by panotaichi.synth); both are git-ignored;
        # prints the size of what will travel (at most 64 MiB) and the command below
    .venv/bin/python tools/gpu_check.py --dry-run --out /tmp/gpu-dry
        # the same parts on the CPU backend at small sizes (a few minutes on 2 cores)

On the GPU machine (Python 3.12, torch with CUDA; no Taichi, no network), with .whl and
tools/gpu_scene carried beside the working tree:

    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl \\
      && PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 python3 tools/gpu_check.py --out "$OUT" --commit COMMIT

docs/GPU.md says more.
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import platform
import re
import runpy
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"
# tools/profile.py would shadow the standard library's `profile` (torch imports cProfile)
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != TOOLS]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ABSENT = ("rerun", "open3d", "mcap", "mcap_protobuf", "foxglove_schemas_protobuf")  # not on the GPU machine
USED = ("cv2", "scipy", "tqdm")  # image files, Hungarian matching, synth's progress bar
SCENE = TOOLS / "gpu_scene"
SCENE_SYNTH = {"seed": 0, "frames": 6, "size": "1200x680"}
WHEELS = ROOT / ".whl"
WHEEL_PINS = ("taichi==1.7.4", "dill==0.4.1", "colorama==0.4.6")  # Taichi and what it imports
TRAVEL_LIMIT = 64 * 2**20
# PanoSLAM (CVPR 2025), running-time table: ms per iteration (/I) and per frame (/F), RTX 4090, Replica.
PAPER = {
    "PanoSLAM": {"tracking_ms_per_iter": 23, "mapping_ms_per_iter": 24, "lifting_ms_per_iter": 64,
                 "tracking_ms_per_frame": 930, "mapping_ms_per_frame": 1345, "lifting_ms_per_frame": 642},
    "SplaTAM": {"tracking_ms_per_iter": 21, "mapping_ms_per_iter": 22,
                "tracking_ms_per_frame": 890, "mapping_ms_per_frame": 1210},
}  # fmt: skip
PARTS = ("env", "kernels", "slam", "profile", "stl", "pytest")
KERNEL_TESTS = ("tests/test_kernels.py", "tests/test_kernels_grad.py", "tests/test_binning.py")


@dataclass(frozen=True)
class Mode:
    name: str
    arch: str  # the backend under test; the kernels part compares it with "cpu"
    deadline: float  # seconds for the whole run
    budgets: dict  # part -> at most this many seconds
    large: dict  # kernels: name -> (width, height, frames) of tools/profile.py's scenes (no twin)
    profile_cases: str
    profile_runs: int
    stl_sizes: str
    stl_runs: int
    slam_size: str  # "" = the scene's own
    slam_frames: int
    slam_budget: str  # config budget: paper | cpu
    pytest_args: tuple
    threads: int  # Taichi CPU threads of each kernels process (0 = all cores)


GPU = Mode(
    name="gpu",
    arch="cuda",
    deadline=480,
    budgets={"env": 60, "kernels": 150, "slam": 150, "profile": 120, "stl": 60, "pytest": 150},
    large={"first_frame_320x240": (320, 240, 1), "mapped_320x240": (320, 240, 5)},
    profile_cases="ff320,ff640,ff1200",
    profile_runs=10,
    stl_sizes="320x240,640x480,1200x680",
    stl_runs=5,
    slam_size="",
    slam_frames=6,
    slam_budget="paper",
    pytest_args=KERNEL_TESTS,
    threads=0,
)
DRY = Mode(
    name="dry-run",
    arch="cpu",
    deadline=420,
    budgets={"env": 60, "kernels": 150, "slam": 120, "profile": 90, "stl": 60, "pytest": 60},
    large={"first_frame_160x120": (160, 120, 1)},
    profile_cases="ff320",
    profile_runs=2,
    stl_sizes="320x240",
    stl_runs=2,
    slam_size="160x90",
    slam_frames=3,
    slam_budget="cpu",
    pytest_args=("tests/test_kernels.py", "-k", "odd_size"),
    threads=1,  # two processes share the two cores in the kernels part
)


# -- imports that must fail ------------------------------------------------------------------------
class _Blocker(importlib.abc.MetaPathFinder):
    def __init__(self, names):
        self.names = frozenset(names)

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.names:
            raise ImportError(f"{name} is not installed on the GPU machine (blocked by tools/gpu_check.py)")
        return None


def block_imports(names) -> None:
    """Make `import NAME` (and its submodules) raise ImportError in this process."""
    sys.meta_path.insert(0, _Blocker(names))


def installed(name: str) -> bool:
    """Whether NAME is importable, whatever block_imports says."""
    return importlib.machinery.PathFinder.find_spec(name) is not None


# -- kernels: the cases and the comparison ---------------------------------------------------------
def twin_cases() -> dict:
    """name -> (scene builder, width, height, sparse): the kernel tests' scenes at their image sizes."""
    import torch

    from tests.helpers import kernel_scenes as ks

    f64 = torch.float64
    return {
        "random_odd_size": (lambda: ks.make_scene(600, seed=1), 37, 27, 0.0),
        "1500_in_one_tile": (ks.one_tile_scene, 20, 18, 0.0),
        "near_plane": (ks.near_plane_scene, 33, 25, 0.0),
        "off_screen": (lambda: ks.make_scene(400, seed=4, spread=3.0), 35, 26, 0.0),
        "no_gaussians": (lambda: ks.make_scene(0), 19, 7, 0.0),
        "all_culled": (lambda: ks.make_scene(50, seed=18, z=(-2.0, 0.01)), 12, 9, 0.0),
        "one_pixel": (ks.one_pixel_scene, 1, 1, 0.0),
        "early_termination": (
            lambda: ks.make_scene(200, seed=6, radius=(0.3, 0.8), opacity=(0.9, 1.0), spread=0.4),
            29,
            23,
            0.0,
        ),
        "opaque_wall": (ks.opaque_wall_scene, 36, 26, 0.0),
        "float64": (lambda: ks.make_scene(300, seed=7, dtype=f64), 21, 17, 0.0),
        "grads_f32": (lambda: ks.make_scene(400, seed=11), 37, 27, 0.0),
        "grads_f64": (lambda: ks.make_scene(400, seed=11, dtype=f64), 37, 27, 0.0),
        "grads_sparse_f64": (lambda: ks.make_scene(400, seed=14, dtype=f64), 37, 27, 0.99),
        "grads_early_termination_f64": (
            lambda: ks.make_scene(150, seed=12, radius=(0.2, 0.6), opacity=(0.6, 1.0), spread=0.4, dtype=f64),
            29,
            23,
            0.0,
        ),
        "opaque_wall_f64": (lambda: ks.opaque_wall_scene(f64), 36, 26, 0.0),
        "grads_near_plane_off_screen_f64": (
            lambda: ks.make_scene(300, seed=13, z=(-0.5, 2.0), spread=2.0, dtype=f64),
            33,
            25,
            0.0,
        ),
    }


PATH_NAMES = {False: "per_gaussian", True: "per_pixel"}  # render(pixel_threads=...): the CPU and the GPU kernels
FWD_TOL = 1e-4  # max abs error of every output against the twin (tests/test_kernels.py)
FWD_TOL_CASE = {"float64": 1e-10}  # test_float64's
GRAD_TOL = 1e-3  # relative error (norm) against the twin (tests/test_kernels_grad.py)


def compare(ref: dict, dut: dict, fwd_tol: float = FWD_TOL, paths=("per_gaussian", "per_pixel")) -> dict:
    """One case's arrays: ref (the CPU backend's, with the twin's under "twin/") against dut (the
    backend under test). Keys "PATH/FIELD" and "PATH/grad_NAME". Returns per path the worst
    errors against the twin (when ref has it) and against ref's same path."""
    res = {}
    for path in paths:
        keys = sorted(k.split("/", 1)[1] for k in dut if k.startswith(path + "/"))
        if not keys:
            continue
        row = {"vs_twin_ok": None, "vs_twin": {}, "vs_cpu": {}}
        ok = True
        for key in keys:
            a = dut[f"{path}/{key}"].astype(float)
            for other, out in (("twin", row["vs_twin"]), (path, row["vs_cpu"])):
                b = ref.get(f"{other}/{key}")
                if b is None:
                    continue
                b = b.astype(float)
                if a.shape != b.shape:
                    out[key] = {"shape": [list(a.shape), list(b.shape)]}
                    ok = ok and other != "twin"
                    continue
                err = float(abs(a - b).max()) if a.size else 0.0
                norm = float((b**2).sum() ** 0.5)
                rel = float(((a - b) ** 2).sum() ** 0.5 / norm) if norm > 0 else (0.0 if err == 0 else float("inf"))
                out[key] = {"max_abs": err, "rel": rel}
                if other == "twin":
                    if key.startswith("grad_"):
                        ok = ok and (rel < GRAD_TOL if norm > 0 else err <= 1e-12)
                    else:
                        ok = ok and err < fwd_tol
        row["vs_twin_ok"] = ok if row["vs_twin"] else None
        res[path] = row
    return res


def worst(rows: dict, which: str, grads: bool, measure: str = "max_abs") -> tuple[float, str]:
    """The largest error of `which` ("vs_twin" / "vs_cpu") over cases and paths: (value, where)."""
    best = (0.0, "")
    for case, per_path in rows.items():
        for path, row in per_path.items():
            for key, e in row.get(which, {}).items():
                if key.startswith("grad_") == grads and measure in e and e[measure] > best[0]:
                    best = (e[measure], f"{case} {path} {key}")
    return best


# -- workers (subprocesses) -----------------------------------------------------------------------
def _emit(path: Path, row: dict) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            pass  # a line cut by a kill
    return rows


def _init_backend(arch: str, threads: int):
    from panotaichi import backend

    return backend.init(arch=arch, threads=threads or None)


def worker_env(args, mode: Mode, out: Path) -> None:
    row = {"python": sys.version.split()[0], "executable": sys.executable, "platform": platform.platform()}
    row["cpus"] = os.cpu_count()
    row["used_packages"] = {n: installed(n) for n in USED}
    row["absent_packages_installed"] = [n for n in ABSENT if installed(n)]
    _emit(out, row)
    import numpy as np
    import torch

    row = {"numpy": np.__version__, "torch": torch.__version__, "torch_cuda": torch.version.cuda}
    row["cuda_available"] = torch.cuda.is_available()
    if row["cuda_available"]:
        p = torch.cuda.get_device_properties(0)
        row.update(gpu=p.name, capability=f"{p.major}.{p.minor}", gpu_memory_gib=round(p.total_memory / 2**30, 1))
    if shutil.which("nvidia-smi"):
        q = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        row["nvidia_smi"] = q.stdout.strip() or q.stderr.strip()
    _emit(out, row)
    import taichi

    t0 = time.perf_counter()
    info = _init_backend(mode.arch, 0)
    row = {
        "taichi": ".".join(map(str, taichi.__version__)),
        "arch": info.arch,
        "device": info.device,
        "threads": info.threads,
    }
    row["init_s"] = round(time.perf_counter() - t0, 2)
    from panotaichi import backend
    from panotaichi.kernels import render, render_dense
    from tests.helpers.kernel_scenes import make_scene

    tensors, K = make_scene(100, seed=10)
    dev = backend.torch_device()
    t0 = time.perf_counter()
    out_ = render(*[t.to(dev) for t in tensors], K.to(dev), 16, 12)
    row["first_render_s"] = round(time.perf_counter() - t0, 2)  # compiles
    ref = render_dense(*tensors, K, 16, 12)
    row["first_render_max_abs_error"] = float((out_.color.cpu() - ref.color).abs().max())
    _emit(out, row)


def _load_profile_module():
    spec = importlib.util.spec_from_file_location("panotaichi_profile_tool", TOOLS / "profile.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def worker_kernels(args, mode: Mode, out: Path) -> None:
    """Every case on this process's backend, both kernel paths (and the twin with --twin), each
    case's arrays into WORK/ROLE-CASE.npz; one line per case in `out`."""
    import numpy as np
    import torch

    info = _init_backend(args.arch, mode.threads)
    from panotaichi import backend
    from panotaichi.kernels import render, render_dense
    from tests.helpers.kernel_scenes import FIELDS, NAMES, render_and_grads

    dev = backend.torch_device()
    both = list(PATH_NAMES)
    cases = {name: (build, w, h, sparse, both) for name, (build, w, h, sparse) in twin_cases().items()}
    if mode.large:  # the path the backend under test renders with, no twin (N x H x W)
        scene = _load_profile_module().scene
        for name, (w, h, frames) in mode.large.items():
            build = lambda w=w, h=h, f=frames: _split(scene(w, h, f, "cpu"))  # noqa: E731
            cases[name] = (build, w, h, 0.0, [mode.arch != "cpu"])
    work = Path(args.work)
    for name, (build, w, h, sparse, paths) in cases.items():
        t0 = time.perf_counter()
        row = {"case": name, "arch": info.arch, "width": w, "height": h}
        try:
            tensors, K = build()
            row.update(gaussians=int(tensors[0].shape[0]), dtype=str(tensors[0].dtype).replace("torch.", ""))
            arrays = {}
            runs = [(PATH_NAMES[p], render, {"pixel_threads": p}) for p in paths]
            if args.twin and len(paths) == 2:
                runs.append(("twin", render_dense, {}))
            on_dev = [t.to(dev) for t in tensors], K.to(dev)
            for label, fn, kw in runs:
                outs, grads = render_and_grads(fn, *on_dev, w, h, sparse=sparse, **kw)
                for field, o in zip(FIELDS, outs):
                    arrays[f"{label}/{field}"] = o.detach().cpu().numpy()
                for gname, g in zip(NAMES, grads):
                    arrays[f"{label}/grad_{gname}"] = g.detach().cpu().numpy()
            if dev == "cuda":
                torch.cuda.synchronize()
            np.savez(work / f"{args.role}-{name}.npz", **arrays)
            row["status"] = "ok"
        except Exception as e:
            row.update(status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc()[-2000:])
        row["seconds"] = round(time.perf_counter() - t0, 2)
        _emit(out, row)


def _split(tensors):
    return tensors[:7], tensors[7]


def worker_slam(args, mode: Mode, out: Path) -> None:
    """Track, map and lift every frame of the scene in turn; one line per frame in `out`."""
    import numpy as np
    import torch

    info = _init_backend(args.arch, 0)
    from panotaichi.config import ReaderConfig, load_config
    from panotaichi.io import detect_layout, open_scene
    from panotaichi.panoptic import PanopticLifter
    from panotaichi.slam import SlamCore

    stop_at = time.monotonic() + args.seconds
    cfg = load_config(preset=detect_layout(args.scene), budget=mode.slam_budget)
    sync = torch.cuda.synchronize if info.arch == "cuda" else (lambda: None)
    with open_scene(args.scene, ReaderConfig(size=mode.slam_size, max_frames=mode.slam_frames, prefetch=0)) as scene:
        intr = scene.intrinsics
        _emit(
            out,
            {
                "config": {
                    "budget": mode.slam_budget,
                    "size": f"{intr.width}x{intr.height}",
                    "frames": len(scene),
                    "tracking_iterations": cfg.tracking.iterations,
                    "mapping_iterations": cfg.mapping.iterations,
                    "lifting_iterations": cfg.panoptic.iterations,
                    "lifting_warmup": [cfg.panoptic.warmup_frames, cfg.panoptic.warmup_iterations],
                    "arch": info.arch,
                    "device": info.device,
                }
            },
        )
        core = SlamCore(cfg, intr)
        lifter = PanopticLifter(cfg, intr, scene.categories, core.gmap)
        for frame in scene:
            sync()
            t0 = time.perf_counter()
            tr = core.track(frame)
            mp = core.map(frame, tr.pose)
            lf = lifter.lift(mp.window)
            sync()
            gt = None if frame.pose_gt is None else np.asarray(frame.pose_gt)
            err = None if gt is None else float(np.linalg.norm(tr.pose[:3, 3] - gt[:3, 3]))
            row = {
                "frame": frame.index,
                "tracking_s": tr.seconds,
                "tracking_iterations": tr.iterations,
                "mapping_s": mp.seconds,
                "mapping_iterations": mp.iterations,
                "lifting_s": lf.seconds,
                "lifting_iterations": lf.iterations,
                "stl_s": lf.stl_seconds,
                "frame_s": time.perf_counter() - t0,
                "gaussians": mp.n_gaussians,
                "position_error_m": err,
                "tracking_loss": tr.loss,
            }
            if info.arch == "cuda":
                row["peak_gpu_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
            _emit(out, row)
            if time.monotonic() > stop_at:
                _emit(out, {"stopped": f"time budget ({args.seconds:.0f} s) spent after frame {frame.index}"})
                break


WORKERS = {"env": worker_env, "kernels": worker_kernels, "slam": worker_slam}


# -- the parent: parts, budgets, outputs ----------------------------------------------------------
class Run:
    """The run's state: results, the deadline, the output folder and the log."""

    def __init__(self, mode: Mode, out: Path, commit: str, deadline: float | None):
        self.mode = mode
        self.out = out
        self.t0 = time.monotonic()
        self.deadline = deadline if deadline is not None else mode.deadline
        self.work = Path(tempfile.mkdtemp(prefix="gpu_check-"))
        self.log = out / "gpu_check.log"
        self.mark = 0  # the log's size when the current part started
        self.results = {
            "tool": "tools/gpu_check.py",
            "mode": mode.name,
            "arch": mode.arch,
            "commit": commit,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "host": platform.node(),
            "deadline_s": self.deadline,
            "paper": PAPER,
            "parts": {},
        }

    def left(self) -> float:
        return self.deadline - (time.monotonic() - self.t0)

    def env(self, **extra) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        env["PYTHONUNBUFFERED"] = "1"
        env.update(extra)
        return env

    def spawn(self, cmd: list[str], stdout: Path | None = None, **env) -> subprocess.Popen:
        with open(self.log, "a") as fh:
            fh.write(f"\n$ {' '.join(cmd)}\n")
        with open(self.log, "ab") as log, open(stdout or os.devnull, "wb") as sink:
            # its own process group (setpgid), so that a timeout kills its children too; setsid
            # would let it outlive the command that started this run
            return subprocess.Popen(
                cmd,
                cwd=ROOT,
                stdout=sink if stdout else log,
                stderr=log,
                stdin=subprocess.DEVNULL,
                env=self.env(**env),
                process_group=0,
            )

    def wait(self, procs: list[subprocess.Popen], seconds: float) -> tuple[list[int | None], bool]:
        """Wait for every process until `seconds` have passed; then kill the rest (their process groups)."""
        end = time.monotonic() + seconds
        codes, timed_out = [], False
        for p in procs:
            try:
                codes.append(p.wait(timeout=max(end - time.monotonic(), 0.1)))
            except subprocess.TimeoutExpired:
                timed_out = True
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
                codes.append(None)
        return codes, timed_out

    def worker(self, name: str, role: str, arch: str, *extra: str) -> tuple[list[str], Path]:
        out = self.work / f"{name}-{role}.jsonl"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--role", role, "--arch", arch]
        cmd += ["--mode", self.mode.name, "--work", str(self.work), *extra]
        return cmd, out

    def tool(self, script_or_module: list[str]) -> list[str]:
        """A command that runs a tool script (or `-m module`) with ABSENT blocked."""
        return [sys.executable, str(Path(__file__).resolve()), "--exec", *script_or_module]

    def keep(self, path: Path) -> None:
        """Append a subprocess's stdout (a file in the work folder, gone at the end) to the log."""
        if path.is_file():
            with open(self.log, "a") as fh:
                fh.write(f"--- stdout of the command above ({path.name}):\n{path.read_text(errors='replace')}\n")

    def output(self) -> str:
        """What the subprocesses of the current part wrote to the log."""
        with open(self.log, "rb") as fh:
            fh.seek(self.mark)
            return fh.read().decode(errors="replace")

    def part(self, name: str, fn) -> dict:
        self.mark = self.log.stat().st_size if self.log.exists() else 0
        budget = min(self.mode.budgets[name], self.left())
        entry: dict = {"budget_s": round(budget, 1)}
        t0 = time.monotonic()
        if budget < 5:
            entry.update(status="skipped", error="no time left before the deadline")
        else:
            try:
                entry.update(fn(budget))
                entry.setdefault("status", "ok")
            except Exception as e:
                entry.update(
                    status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc()[-3000:]
                )
        entry["seconds"] = round(time.monotonic() - t0, 1)
        self.results["parts"][name] = entry
        self.write()
        print(summary_lines(name, entry)[0], flush=True)
        return entry

    def write(self) -> None:
        self.results["elapsed_s"] = round(time.monotonic() - self.t0, 1)
        tmp = self.out / "gpu_check.json.tmp"
        tmp.write_text(json.dumps(self.results, indent=1, default=str) + "\n")
        tmp.replace(self.out / "gpu_check.json")
        (self.out / "summary.txt").write_text(summary(self.results))


def _status(codes, timed_out, rows_ok: bool = True) -> str:
    if timed_out:
        return "timeout"
    if any(c not in (0, None) for c in codes) or not rows_ok:
        return "failed"
    return "ok"


def _problem(text: str, n: int = 2500) -> str:
    """The last Python traceback in a process's output, else its last lines."""
    at = text.rfind("Traceback (most recent call last)")
    return (text[at:] if at >= 0 else text)[-n:].strip()


def _failure(run: "Run", codes, timed_out: bool) -> str:
    what = "ran out of its time budget" if timed_out else f"exit codes {codes}"
    return f"{what}; output: {_problem(run.output())}"


def part_env(run: Run, budget: float) -> dict:
    cmd, out = run.worker("env", "dut", run.mode.arch)
    codes, timed_out = run.wait([run.spawn(cmd)], budget)
    entry = {}
    for row in _read_jsonl(out):
        entry.update(row)
    entry["status"] = _status(codes, timed_out, "first_render_max_abs_error" in entry)
    if entry["status"] != "ok":
        entry["error"] = _failure(run, codes, timed_out)
    return entry


def part_kernels(run: Run, budget: float) -> dict:
    """The reference (CPU backend, with the twin) and the backend under test in two processes at once."""
    ref_cmd, ref_out = run.worker("kernels", "ref", "cpu", "--twin")
    dut_cmd, dut_out = run.worker("kernels", "dut", run.mode.arch)
    codes, timed_out = run.wait([run.spawn(ref_cmd), run.spawn(dut_cmd)], budget)
    import numpy as np

    ref_rows = {r["case"]: r for r in _read_jsonl(ref_out)}
    dut_rows = {r["case"]: r for r in _read_jsonl(dut_out)}
    cases, failed = {}, []
    for name, row in dut_rows.items():
        if row.get("status") != "ok" or ref_rows.get(name, {}).get("status") != "ok":
            failed.append(
                {"case": name, "dut": row.get("error"), "ref": ref_rows.get(name, {}).get("error", "missing")}
            )
            continue
        with np.load(run.work / f"ref-{name}.npz") as r, np.load(run.work / f"dut-{name}.npz") as d:
            cases[name] = compare(dict(r), dict(d), FWD_TOL_CASE.get(name, FWD_TOL))
    primary = "per_pixel" if run.mode.arch != "cpu" else "per_gaussian"
    twin_ok = {p: [n for n, c in cases.items() if c.get(p, {}).get("vs_twin_ok") is True] for p in PATH_NAMES.values()}
    twin_bad = {
        p: [n for n, c in cases.items() if c.get(p, {}).get("vs_twin_ok") is False] for p in PATH_NAMES.values()
    }
    entry = {
        "arch": run.mode.arch,
        "primary_path": primary,
        "tolerances": {"forward_max_abs": FWD_TOL, "forward_max_abs_by_case": FWD_TOL_CASE, "gradient_rel": GRAD_TOL},
        "cases_run": len(dut_rows),
        "cases_compared": len(cases),
        "twin_cases": sum(1 for c in cases.values() if c.get(primary, {}).get("vs_twin_ok") is not None),
        "within_tolerance_of_twin": {p: len(v) for p, v in twin_ok.items()},
        "outside_tolerance_of_twin": twin_bad,
        "worst_vs_twin": {
            "forward_max_abs": worst(cases, "vs_twin", False),
            "gradient_rel": worst(cases, "vs_twin", True, "rel"),
        },
        "worst_vs_cpu": {
            "forward_max_abs": worst(cases, "vs_cpu", False),
            "gradient_max_abs": worst(cases, "vs_cpu", True),
            "gradient_rel": worst(cases, "vs_cpu", True, "rel"),
        },
        "case_seconds": {n: r.get("seconds") for n, r in dut_rows.items()},
        "failed_cases": failed,
        "cases": cases,
    }
    bad = failed or any(twin_bad.values())
    entry["status"] = _status(codes, timed_out, not bad and bool(cases))
    if codes != [0, 0] and not timed_out:
        entry["error"] = _failure(run, codes, timed_out)
    return entry


def _median(xs):
    return round(statistics.median(xs), 2) if xs else None


def part_slam(run: Run, budget: float) -> dict:
    scene = ensure_scene(run.log)
    cmd, out = run.worker("slam", "dut", run.mode.arch, "--scene", str(scene), "--seconds", str(max(budget - 60, 10)))
    codes, timed_out = run.wait([run.spawn(cmd)], budget)
    rows = _read_jsonl(out)
    config = next((r["config"] for r in rows if "config" in r), {})
    frames = [r for r in rows if "frame" in r]
    later = [r for r in frames if r["frame"] > 0]  # frame 0 initialises the map and compiles the kernels

    def per_iter(key):
        return _median([1e3 * r[f"{key}_s"] / r[f"{key}_iterations"] for r in later if r[f"{key}_iterations"]])

    entry = {
        "config": config,
        "frames_done": len(frames),
        "ms_per_iteration": {
            "tracking": per_iter("tracking"),
            "mapping": per_iter("mapping"),
            "lifting": per_iter("lifting"),
            "lifting_without_stl": _median(
                [
                    1e3 * (r["lifting_s"] - r["stl_s"]) / r["lifting_iterations"]
                    for r in later
                    if r["lifting_iterations"]
                ]
            ),
        },
        "ms_per_frame": {
            k: _median([1e3 * r[f"{k}_s"] for r in later]) for k in ("tracking", "mapping", "lifting", "stl")
        },
        "frame_ms": _median([1e3 * r["frame_s"] for r in later]),
        "first_frame_ms": round(1e3 * frames[0]["frame_s"]) if frames else None,
        "gaussians": frames[-1]["gaussians"] if frames else None,
        "peak_gpu_memory_gib": frames[-1].get("peak_gpu_memory_gib") if frames else None,
        "max_position_error_cm": max(
            (100 * r["position_error_m"] for r in frames if r["position_error_m"] is not None), default=None
        ),
        "frames": frames,
        "stopped": next((r["stopped"] for r in rows if "stopped" in r), None),
        "paper": PAPER,
    }
    entry["status"] = _status(codes, timed_out, len(later) > 0)
    if entry["status"] != "ok":
        entry["error"] = _failure(run, codes, timed_out)
    return entry


def part_profile(run: Run, budget: float) -> dict:
    m = run.mode
    runs = []
    end = time.monotonic() + budget
    variants = (("both layers, all gradients", ""), ("tracking: colour, means only", "--layers color --grads means"))
    for label, extra in variants:
        left = end - time.monotonic()
        if left < 5:
            runs.append({"label": label, "status": "skipped", "rows": []})
            continue
        stdout = run.work / f"profile-{len(runs)}.jsonl"
        args = f"tools/profile.py --arch {m.arch} --json --cases {m.profile_cases} --runs {m.profile_runs} {extra}"
        cmd = run.tool(args.split() + ["--stl", ""])
        codes, timed_out = run.wait([run.spawn(cmd, stdout=stdout)], left)
        run.keep(stdout)
        rows = [r for r in _read_jsonl(stdout) if "case" in r]
        status = _status(codes, timed_out, bool(rows))
        runs.append({"label": label, "status": status, "rows": rows, "exit": codes, "timed_out": timed_out})
    entry = {"runs": runs}
    entry["status"] = runs[0]["status"]
    if entry["status"] != "ok":
        entry["error"] = _failure(run, runs[0].get("exit"), runs[0].get("timed_out", False))
    return entry


def part_stl(run: Run, budget: float) -> dict:
    m = run.mode
    scene = ensure_scene(run.log)
    stdout = run.work / "stl.json"
    args = ["tools/bench_stl.py", "--arch", m.arch, "--json", "--sizes", m.stl_sizes, "--runs", str(m.stl_runs)]
    cmd = run.tool(args + ["--scene", str(scene), "--gap", "1"])
    codes, timed_out = run.wait([run.spawn(cmd, stdout=stdout)], budget)
    run.keep(stdout)
    text = stdout.read_text() if stdout.is_file() else ""
    start = re.search(r"^\{", text, re.M)  # after Taichi's banner
    try:
        entry = json.loads(text[start.start() :]) if start else {"rows": []}
    except json.JSONDecodeError:
        entry = {"rows": []}
    entry["status"] = _status(codes, timed_out, bool(entry.get("rows")))
    if entry["status"] != "ok":
        entry["error"] = _failure(run, codes, timed_out)
    return entry


def part_pytest(run: Run, budget: float) -> dict:
    stdout = run.work / "pytest.txt"
    args = ["-m", "pytest", "-v", "-p", "no:cacheprovider", *run.mode.pytest_args]
    cmd = run.tool(args)
    codes, timed_out = run.wait([run.spawn(cmd, stdout=stdout, PANOTAICHI_TEST_ARCH=run.mode.arch)], budget)
    run.keep(stdout)
    text = stdout.read_text(errors="replace") if stdout.is_file() else ""
    outcomes = re.findall(r"^(tests/\S+) (PASSED|FAILED|ERROR|SKIPPED|XFAIL|XPASS)", text, re.M)
    counts: dict[str, int] = {}
    for _, o in outcomes:
        counts[o.lower()] = counts.get(o.lower(), 0) + 1
    entry = {
        "tests": list(run.mode.pytest_args),
        "arch": run.mode.arch,
        "counts": counts,
        "failed": [t for t, o in outcomes if o in ("FAILED", "ERROR")],
        "last_line": text.strip().splitlines()[-1] if text.strip() else "",
        "failure_text": text[text.find("= FAILURES =") :][-4000:] if "= FAILURES =" in text else "",
    }
    entry["status"] = _status(codes, timed_out, bool(outcomes))
    if entry["status"] == "failed" and not entry["failed"]:
        entry["error"] = f"exit codes {codes}; output tail: {text[-1500:]}"
    return entry


PART_FNS = {
    "env": part_env,
    "kernels": part_kernels,
    "slam": part_slam,
    "profile": part_profile,
    "stl": part_stl,
    "pytest": part_pytest,
}


# -- the scene and the wheels ----------------------------------------------------------------------
def scene_ready(folder: Path = SCENE) -> bool:
    traj = folder / "traj.txt"
    return traj.is_file() and len(traj.read_text().split("\n")) > SCENE_SYNTH["frames"] - 1


def ensure_scene(log: Path | None = None, folder: Path = SCENE) -> Path:
    """The scene of the slam and stl parts: tools/gpu_scene/ (made here by --prepare and carried),
    else made now (panotaichi.synth is deterministic: the same bytes)."""
    if scene_ready(folder):
        return folder
    from panotaichi.config import SynthConfig
    from panotaichi.synth.generate import synth_scene

    t0 = time.perf_counter()
    synth_scene(folder, SynthConfig(**SCENE_SYNTH), progress=False)
    if log is not None:
        with open(log, "a") as fh:
            fh.write(f"made the scene {folder} in {time.perf_counter() - t0:.1f} s\n")
    return folder


def travel_size() -> int:
    """Bytes of what the device tool sends: tracked and untracked-not-ignored files, .whl, the scene."""
    names = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    total = sum((ROOT / n.decode()).stat().st_size for n in names if n and (ROOT / n.decode()).is_file())
    for extra in (WHEELS, SCENE):
        total += sum(f.stat().st_size for f in extra.rglob("*") if f.is_file()) if extra.is_dir() else 0
    return total


DEVICE_COMMAND = (
    "python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl "
    '&& PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 python3 tools/gpu_check.py --out "$OUT" --commit {commit}'
)


def prepare() -> int:
    WHEELS.mkdir(exist_ok=True)
    have = {p.name.split("-")[0].lower() for p in WHEELS.glob("*.whl")}
    want = [pin for pin in WHEEL_PINS if pin.split("==")[0] not in have]
    if want:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "--python-version", "3.12"]
        cmd += ["--implementation", "cp", "--platform", "manylinux_2_27_x86_64", "--platform", "manylinux2014_x86_64"]
        subprocess.run(cmd + ["-d", str(WHEELS), *want], check=True)
    for p in sorted(WHEELS.glob("*.whl")):
        print(f"{p.relative_to(ROOT)}  {p.stat().st_size / 1e6:.2f} MB")
    t0 = time.perf_counter()
    made = not scene_ready()
    ensure_scene()
    size = sum(f.stat().st_size for f in SCENE.rglob("*") if f.is_file())
    print(
        f"{SCENE.relative_to(ROOT)}/  {size / 1e6:.1f} MB"
        + (f" (made in {time.perf_counter() - t0:.0f} s)" if made else "")
    )
    total = travel_size()
    print(f"what travels: {total / 2**20:.1f} MiB of at most {TRAVEL_LIMIT / 2**20:.0f} MiB")
    commit = _git_commit()
    print(f"carry: [{json.dumps(str(WHEELS.relative_to(ROOT)))}, {json.dumps(str(SCENE.relative_to(ROOT)))}]")
    print("command:", DEVICE_COMMAND.format(commit=commit))
    return 0 if total <= TRAVEL_LIMIT else 1


def _git_commit() -> str:
    try:
        q = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
        )
        return q.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# -- the summary -----------------------------------------------------------------------------------
def _f(x, fmt="{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def _w(pair, fmt="{:.1e}") -> str:
    """A (value, where) pair of `worst`."""
    value, where = pair
    return f"{fmt.format(value)} ({where})" if where else f"{fmt.format(value)} (all equal)"


def summary_lines(name: str, e: dict) -> list[str]:
    head = f"[{e.get('status', '?')}] {name:8s} {e.get('seconds', 0):6.1f} s"
    lines = []
    st = e.get("status")
    if st in ("failed", "timeout", "skipped") and e.get("error"):
        lines.append("  " + e["error"].strip().splitlines()[-1][:300] if e["error"].strip() else "")
    if name == "env" and "python" in e:
        lines.append(
            f"  Python {e.get('python')}, numpy {e.get('numpy')}, torch {e.get('torch')} (CUDA {e.get('torch_cuda')}), "
            f"Taichi {e.get('taichi')} on {e.get('arch')} ({e.get('device')}); {e.get('cpus')} CPUs"
        )
        if e.get("nvidia_smi"):
            lines.append(f"  nvidia-smi: {e['nvidia_smi']}")
        missing = [n for n, ok in e.get("used_packages", {}).items() if not ok]
        lines.append(
            f"  missing packages the core uses: {', '.join(missing) or 'none'}; installed packages it does without: "
            f"{', '.join(e.get('absent_packages_installed', [])) or 'none'} (blocked in every part)"
        )
        if "first_render_s" in e:
            lines.append(
                f"  Taichi init {e.get('init_s')} s, first render (compiles) {e['first_render_s']} s, "
                f"max abs error vs the twin {e['first_render_max_abs_error']:.1e}"
            )
    if name == "kernels" and "cases_run" in e:
        prim = e["primary_path"]
        ok = e["within_tolerance_of_twin"]
        n = e["twin_cases"]
        lines.append(
            f"  {e['cases_run']} cases on {e['arch']} ({n} with the dense twin), within the tests' tolerances of "
            f"the twin (forward max abs 1e-4, 1e-10 on float64; gradients 1e-3 relative): per-pixel path "
            f"{ok['per_pixel']}/{n}, per-Gaussian path {ok['per_gaussian']}/{n}; {e['arch']} renders with {prim}"
        )
        bad = {p: v for p, v in e["outside_tolerance_of_twin"].items() if v}
        if bad:
            lines.append(f"  outside: {bad}")
        w = e["worst_vs_twin"]
        lines.append(f"  worst vs twin: forward {_w(w['forward_max_abs'])}, gradient {_w(w['gradient_rel'])} relative")
        w = e["worst_vs_cpu"]
        lines.append(
            f"  {e['arch']} vs the cpu backend, same inputs and path: outputs max abs {_w(w['forward_max_abs'])}, "
            f"gradients max abs {_w(w['gradient_max_abs'])}, max relative {_w(w['gradient_rel'])}"
        )
        for f in e.get("failed_cases", []):
            lines.append(f"  case {f['case']} failed: {f['dut'] or f['ref']}")
    if name == "slam" and e.get("config"):
        c, it, fr = e["config"], e["ms_per_iteration"], e["ms_per_frame"]
        pano, spla = PAPER["PanoSLAM"], PAPER["SplaTAM"]
        lines.append(
            f"  {c['size']}, {c['budget']} budget ({c['tracking_iterations']} / {c['mapping_iterations']} / "
            f"{c['lifting_iterations']} iterations; lifting warm-up {c['lifting_warmup'][1]} on the first "
            f"{c['lifting_warmup'][0]} frames), {e['frames_done']} frames, medians over frames 1+ on "
            f"{c['arch']} ({c['device']}):"
        )
        lines.append("               ms/iteration  PanoSLAM  SplaTAM   ms/frame  PanoSLAM  SplaTAM   (paper: RTX 4090)")
        for k in ("tracking", "mapping", "lifting"):
            lines.append(
                f"    {k:9s}  {_f(it[k]):>12s}  {pano[f'{k}_ms_per_iter']:>8}  "
                f"{spla.get(f'{k}_ms_per_iter', '-'):>7}  {_f(fr[k], '{:.0f}'):>9s}  {pano[f'{k}_ms_per_frame']:>8}  "
                f"{spla.get(f'{k}_ms_per_frame', '-'):>7}"
            )
        lines.append(
            f"  lifting without STL {_f(it['lifting_without_stl'])} ms/iteration, "
            f"STL {_f(fr['stl'], '{:.0f}')} ms/frame; "
            f"first frame {e['first_frame_ms']} ms (compiles); {e['gaussians']} Gaussians; "
            f"largest position error {_f(e['max_position_error_cm'], '{:.2f}')} cm"
            + (f"; peak torch GPU memory {e['peak_gpu_memory_gib']} GiB" if e.get("peak_gpu_memory_gib") else "")
        )
        if e.get("stopped"):
            lines.append(f"  {e['stopped']}")
    if name == "profile":
        for r in e.get("runs", []):
            lines.append(f"  {r['label']} ({r['status']}):")
            for row in r["rows"]:
                lines.append(
                    f"    {row['width']}x{row['height']} N={row['gaussians']:>7d}  bin {row['binning_ms']:7.2f}  "
                    f"fwd {row['forward_ms']:7.2f}  bwd {row['backward_ms']:7.2f}  "
                    f"fwd+bwd {row['fwd_bwd_ms']:7.2f} ms  "
                    f"{row['pairs_per_s'] / 1e6:7.1f} Mpairs/s"
                )
    if name == "stl":
        for row in e.get("rows", []):
            lines.append(
                f"  {row['size']:>9s} T={row['T']}: {row['points']} points, {row['stl_ms']:.1f} ms/call "
                f"(Taichi {row['taichi_ms']:.1f} ms), {row['points_per_s'] / 1e6:.1f} M points/s"
            )
    if name == "pytest" and "counts" in e:
        c = e["counts"]
        lines.append(
            f"  {' '.join(e['tests'])} on {e['arch']}: "
            + ", ".join(f"{v} {k}" for k, v in sorted(c.items()))
            + (f"; failed: {', '.join(e['failed'][:10])}" if e["failed"] else "")
        )
    return [head] + [x for x in lines if x]


def summary(results: dict) -> str:
    env = results["parts"].get("env", {})
    where = env.get("device") or results["arch"]
    out = [
        f"panotaichi GPU check ({results['mode']}): {results['arch']} on {where}, commit {results['commit']}, "
        f"started {results['started']} on {results['host']}, {results.get('elapsed_s', 0):.0f} s of a "
        f"{results['deadline_s']:.0f} s budget",
        "",
    ]
    for name, entry in results["parts"].items():
        out += summary_lines(name, entry)
    return "\n".join(out) + "\n"


# -- entry ---------------------------------------------------------------------------------------
def _exec(argv: list[str]) -> int:
    """--exec SCRIPT ARGS / --exec -m MODULE ARGS: run it in this process with ABSENT blocked."""
    block_imports(ABSENT)
    if argv[0] == "-m":
        sys.argv = [argv[1], *argv[2:]]
        runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = argv
        runpy.run_path(str(ROOT / argv[0]), run_name="__main__")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--exec"]:
        return _exec(argv[1:])
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default=os.environ.get("OUT", ""), help="output folder (default: $OUT)")
    ap.add_argument("--dry-run", action="store_true", help="the same parts on the CPU backend, small sizes")
    ap.add_argument("--prepare", action="store_true", help="download the wheels into .whl/, make tools/gpu_scene/")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma list of {', '.join(PARTS)}")
    ap.add_argument("--deadline", type=float, default=None, help="seconds for the whole run (480 GPU, 420 dry run)")
    ap.add_argument("--commit", default="", help="the commit checked (default: git rev-parse, where there is git)")
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)
    ap.add_argument("--role", default="dut", help=argparse.SUPPRESS)
    ap.add_argument("--arch", default="cuda", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="gpu", help=argparse.SUPPRESS)
    ap.add_argument("--work", default="", help=argparse.SUPPRESS)
    ap.add_argument("--twin", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scene", default="", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        block_imports(ABSENT)
        mode = DRY if args.mode == DRY.name else GPU
        out = Path(args.work) / f"{args.worker}-{args.role}.jsonl"
        WORKERS[args.worker](args, mode, out)
        return 0
    if args.prepare:
        return prepare()
    if not args.out:
        ap.error("no output folder: give --out DIR or set OUT")
    parts = [p for p in args.parts.split(",") if p]
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        ap.error(f"unknown part(s) {unknown}; choose from {list(PARTS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = Run(DRY if args.dry_run else GPU, out, args.commit or _git_commit(), args.deadline)
    print(f"gpu_check ({run.mode.name}) on {run.mode.arch}: {', '.join(parts)}; results in {out}", flush=True)
    try:
        for name in parts:
            run.part(name, lambda budget, name=name: PART_FNS[name](run, budget))
    finally:
        run.write()
        shutil.rmtree(run.work, ignore_errors=True)
    print(summary(run.results), end="", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
