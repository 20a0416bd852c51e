"""Time the splatting kernels: binning, forward, backward, and forward+backward together.

Cases (--cases): first-frame SLAM maps at 320x240, 640x480 and 1200x680 (one Gaussian per pixel
of a synthetic depth image, one-pixel screen radius, opacity 0.5: what tracking renders after
the first frame) and `mapped`, a 320x240 view of five overlapping frames' Gaussians. Prints the
median of --runs runs (after one warm-up that compiles), Gaussians, contributing pairs
(alpha >= 1/255, before early termination), pairs/s of forward+backward, backend and machine.

    .venv/bin/python tools/profile.py                      # all cases on the CPU
    .venv/bin/python tools/profile.py --arch cuda --json   # a GPU, machine-readable
    .venv/bin/python tools/profile.py --cases ff320 --layers color --grads means  # tracking
    .venv/bin/python tools/profile.py --cases ff320 --stl 320x240         # plus the STL kernel
    .venv/bin/python tools/profile.py --run RUN --cases "" --stl ""       # a real map (case `run`)

--run RUN adds the case `run`: the map of a `panotaichi stream` run folder's checkpoint, as
mapping renders it at the run's last tracked pose (RUN/scene.json gives the camera): opaque,
grown over the whole sequence, with its Gaussians out of view.
"""

import argparse
import contextlib
import json
import math
import os
import platform
import statistics
import sys
import time

import torch

# Taichi prints its banners on stdout; send them to stderr so that --json output stays parseable.
with contextlib.redirect_stdout(sys.stderr):
    from panotaichi import backend
    from panotaichi.kernels import render
    from panotaichi.kernels.api import _DTYPES
    from panotaichi.kernels.config import ALPHA_MIN, TILE, KernelConfig
    from panotaichi.kernels.footprint import k4_of
    from panotaichi.kernels.jobs import project_and_bin
    from panotaichi.slam.pose import quat_to_rotmat_torch

CASES = {"ff320": (320, 240, 1), "ff640": (640, 480, 1), "ff1200": (1200, 680, 1), "mapped": (320, 240, 5)}


def synthetic_depth(width: int, height: int) -> torch.Tensor:
    """(H,W) metres: a slanted wall with ripples and a box in front (depth edges matter)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij"
    )
    d = 2.5 + 0.8 * u / width + 0.1 * torch.sin(u / 23.0) * torch.cos(v / 17.0)
    box = (abs(u / width - 0.4) < 0.15) & (abs(v / height - 0.55) < 0.2)
    return torch.where(box, d - 1.2, d)


def scene(width: int, height: int, frames: int, device: str):
    """Camera-frame Gaussians of `frames` overlapping views (shifted by up to 10 cm) and K."""
    f = 0.8 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    depth = synthetic_depth(width, height)
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij"
    )
    pts = torch.stack([(u - K[0, 2]) / f * depth, (v - K[1, 2]) / f * depth, depth], -1)
    pts = pts.reshape(-1, 3)
    g = torch.Generator().manual_seed(0)
    means = torch.cat(
        [pts + torch.tensor([0.1 * math.sin(2.4 * i), 0.05 * math.cos(2.4 * i), 0.0]) * (i > 0) for i in range(frames)]
    )
    n = means.shape[0]
    radius = means[:, 2] / f  # one pixel on screen, as SplaTAM initialises
    cols = torch.rand(n, 3, generator=g)
    opac = torch.full((n,), 0.5)
    tensors = [means, cols, radius, opac, torch.rand(n, 3, generator=g), radius.clone(), opac.clone(), K]
    return [t.to(device) for t in tensors]


def contributing_pairs(means, radius, opacity, K, width, height) -> int:
    """Pixels with alpha >= 1/255 summed over Gaussians (colour layer): the small ones counted on a
    shared window around their centres, the few large ones (a grown map has some) one by one."""
    z = means[:, 2]
    ok = z > 0.01
    f = 0.5 * (K[0, 0] + K[1, 1])
    u = K[0, 0] * means[ok, 0] / z[ok] + K[0, 2]
    v = K[1, 1] * means[ok, 1] / z[ok] + K[1, 2]
    r = f * radius[ok] / z[ok]
    o = opacity[ok]
    reach = r * torch.sqrt(2 * torch.log(255 * o).clamp(min=0))

    def alpha_count(pu, pv, uu, vv, rr, oo):
        inside = (pu >= 0) & (pu < width) & (pv >= 0) & (pv < height)
        a = (oo * torch.exp(-((pu - uu) ** 2 + (pv - vv) ** 2) / (2 * rr * rr))).clamp(max=0.99)
        return int((inside & (a >= ALPHA_MIN)).sum())

    small, window = reach <= 8, 9
    total = 0
    for dy in range(-window, window + 1):
        for dx in range(-window, window + 1):
            pu, pv = torch.round(u[small]) + dx, torch.round(v[small]) + dy
            total += alpha_count(pu, pv, u[small], v[small], r[small], o[small])
    for i in torch.nonzero(~small)[:, 0].tolist():
        c, cu, cv = int(math.ceil(float(reach[i]))) + 1, float(u[i]), float(v[i])
        x0, x1 = max(0, math.floor(cu) - c), min(width, math.floor(cu) + c + 1)
        y0, y1 = max(0, math.floor(cv) - c), min(height, math.floor(cv) + c + 1)
        if x0 < x1 and y0 < y1:
            xs, ys = torch.arange(x0, x1, dtype=u.dtype), torch.arange(y0, y1, dtype=u.dtype)
            pv, pu = torch.meshgrid(ys, xs, indexing="ij")
            total += alpha_count(pu, pv, u[i], v[i], r[i], o[i])
    return total


def pose_autograd(means_world: torch.Tensor) -> None:
    """What a fused pose-gradient kernel could save: torch autograd of means_cam = R(q) m + t,
    as tracking computes it, and its backward to (q, t) given dL/dmeans_cam. means (N,3)."""
    q = torch.tensor([0.01, -0.02, 0.03, 1.0], requires_grad=True)
    t = torch.tensor([0.01, 0.02, -0.01], requires_grad=True)
    cam = means_world @ quat_to_rotmat_torch(q).T + t
    cam.backward(torch.ones_like(cam))


def median_ms(fn, runs: int) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds of `runs` calls after one warm-up call.

    The CPU time (all threads of this process) is reported beside the wall time because the
    2-core machine is shared: wall time then measures the neighbours as much as the kernels."""
    fn()  # warm-up: compiles (or loads from Taichi's offline cache)
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def run_scene(run_dir: str, device: str):
    """(tensors as `scene` returns them, width, height): RUN's checkpoint map at its last pose."""
    from pathlib import Path

    from panotaichi.map import GaussianMap
    from panotaichi.pipeline.checkpoint import load_checkpoint
    from panotaichi.slam.pose import world_to_camera

    with open(Path(run_dir) / "scene.json") as f:
        meta = json.load(f)
    (fx, fy, cx, cy), (width, height) = meta["camera"], meta["size"]
    data = load_checkpoint(Path(run_dir))
    gmap = GaussianMap(device=device)
    gmap.load_state_dict(data["core"]["map"])
    snap = gmap.snapshot()
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32)
    means = world_to_camera(snap.means, data["rows"][-1][3])
    tensors = [means, snap.colors, snap.radius, snap.opacity, snap.sem, snap.sem_radius, snap.sem_opacity, K]
    return [t.detach().contiguous().to(device) for t in tensors], width, height


def tile_share(width: int, height: int, share: float, device: str):
    """A fixed random share of the image's tiles, as a lifting step draws them; None for all."""
    if share >= 1.0:
        return None
    shape = (-(-height // TILE), -(-width // TILE))
    order = torch.randperm(shape[0] * shape[1], generator=torch.Generator().manual_seed(0))
    mask = torch.zeros(shape[0] * shape[1], dtype=torch.bool)
    mask[order[: max(1, math.ceil(share * mask.numel()))]] = True
    return mask.view(shape).to(device)


def profile_case(
    name: str, runs: int, layers: str, grads: str, device: str, run_dir: str | None = None, tiles: float = 1.0
) -> dict:
    if name == "run":
        tensors, width, height = run_scene(run_dir, device)
    else:
        width, height, frames = CASES[name]
        tensors = scene(width, height, frames, device)
    means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K = tensors
    color, semantic = layers in ("both", "color"), layers in ("both", "semantic")
    leaves = [means] if grads == "means" else tensors[:7]
    for t in leaves:
        t.requires_grad_(True)
    info = backend.info()
    cfg = KernelConfig(
        dtype=_DTYPES[means.dtype],
        gpu=info.arch != "cpu",
        color=color,
        semantic=semantic,
        grad_appearance=grads == "all",
    )
    lay = ([(rgb, radius, opacity)] if color else []) + ([(sem, sem_radius, sem_opacity)] if semantic else [])
    val_l, rad_l, opa_l = [torch.stack([t[i].detach() for t in lay]).contiguous() for i in range(3)]
    k4 = k4_of(K)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def binning():
        backend.launch(project_and_bin, cfg, means.detach(), rad_l, opa_l, val_l, k4, width, height)
        sync()

    mask = tile_share(width, height, tiles, device)

    def forward():
        out = render(*tensors, width, height, layers=layers, tiles=mask)
        sync()
        return out

    def fwd_bwd():
        out = [o for o in forward() if o is not None]
        torch.autograd.backward(out, [torch.ones_like(o) for o in out])
        sync()

    out = [o for o in forward() if o is not None]
    ones = [torch.ones_like(o) for o in out]

    def backward():
        torch.autograd.backward(out, ones, retain_graph=True)
        sync()

    t_bin = median_ms(binning, runs)
    t_fwd = median_ms(forward, runs)
    t_bwd = median_ms(backward, runs)
    t_all = median_ms(fwd_bwd, runs)
    t_pose = median_ms(lambda: pose_autograd(means.detach()), runs)
    pairs = sum(contributing_pairs(means.detach(), r.detach(), o.detach(), K, width, height) for _, r, o in lay)
    row = {
        "case": name,
        "width": width,
        "height": height,
        "gaussians": means.shape[0],
        "layers": layers,
        "grads": grads,
        "tiles": tiles,
        "contributing_pairs": pairs,
    }
    for key, (wall, cpu) in (
        ("binning", t_bin),
        ("forward", t_fwd),
        ("backward", t_bwd),
        ("fwd_bwd", t_all),
        ("pose_autograd", t_pose),
    ):
        row[f"{key}_ms"], row[f"{key}_cpu_ms"] = round(wall, 2), round(cpu, 2)
    row.update(
        {
            "binning_share": round(t_bin[0] / t_all[0], 3),
            "pairs_per_s": round(pairs / (t_all[0] / 1e3)),
            "runs": runs,
            "backend": info.arch,
            "device": info.device,
            "machine": f"{platform.machine()} {platform.processor() or platform.node()}, load {os.getloadavg()[0]:.1f}",
        }
    )
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arch", default="cpu", choices=backend.ARCHES)
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma list of {list(CASES)}")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--run", default=None, metavar="RUN", help="also time case `run`: RUN/checkpoint.pt's map")
    ap.add_argument("--layers", default="both", choices=["both", "color", "semantic"])
    ap.add_argument(
        "--grads",
        default="all",
        choices=["all", "means"],
        help="means: gradients w.r.t. means_cam only, as tracking needs",
    )
    ap.add_argument(
        "--tiles",
        type=float,
        default=1.0,
        metavar="SHARE",
        help="render only this share of the tiles (fixed, drawn at random), as a lifting step does",
    )
    ap.add_argument("--json", action="store_true", help="one JSON object per case on stdout")
    ap.add_argument(
        "--stl",
        default="320x240,640x480",
        metavar="SIZES",
        help="also time Spatial-Temporal Lifting (T=4) at these sizes, via tools/bench_stl.py; empty to skip",
    )
    ap.add_argument(
        "--no-pin", action="store_true", help="leave Taichi's CPU worker threads unpinned (see panotaichi/affinity.py)"
    )
    args = ap.parse_args(argv)
    names = [c for c in args.cases.split(",") if c] + (["run"] if args.run else [])
    bad = [c for c in names if c not in CASES and c != "run"]
    if bad:
        print(f"error: unknown case(s) {bad}; choose from {list(CASES)}", file=sys.stderr)
        return 2
    missing = [f for f in ("scene.json", "checkpoint.pt") if args.run and not os.path.isfile(os.path.join(args.run, f))]
    if missing:
        print(f"error: --run {args.run}: not a run folder with a checkpoint (no {', '.join(missing)})", file=sys.stderr)
        return 2
    try:
        with contextlib.redirect_stdout(sys.stderr):
            backend.init(arch=args.arch, pin_workers=not args.no_pin)
    except RuntimeError as e:  # e.g. --arch cuda on a machine without an NVIDIA GPU
        print(f"error: {e}", file=sys.stderr)
        return 2
    device = backend.torch_device()
    for name in names:
        row = profile_case(name, args.runs, args.layers, args.grads, device, args.run, args.tiles)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(
                f"{name:7s} {row['width']}x{row['height']} N={row['gaussians']:>7d} "
                f"pairs={row['contributing_pairs']:>8d}  bin {row['binning_ms']:7.2f} ms  "
                f"fwd {row['forward_ms']:7.2f} ms  bwd {row['backward_ms']:7.2f} ms  "
                f"fwd+bwd {row['fwd_bwd_ms']:7.2f} ms (cpu {row['fwd_bwd_cpu_ms']:.1f} ms)  "
                f"({100 * row['binning_share']:.0f}% bin)"
                f"  {row['pairs_per_s'] / 1e6:.1f} Mpairs/s  pose autograd "
                f"{row['pose_autograd_ms']:.2f} ms  [{row['backend']}, "
                f"{row['device']}]",
                flush=True,
            )
    if args.stl:
        # The STL kernel's own benchmark, run in this process on the same backend.
        import importlib.util

        spec = importlib.util.spec_from_file_location(
            "bench_stl", os.path.join(os.path.dirname(__file__), "bench_stl.py")
        )
        bench_stl = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench_stl)
        return bench_stl.main(["--arch", args.arch, "--sizes", args.stl] + (["--json"] if args.json else []))
    return 0


if __name__ == "__main__":
    sys.exit(main())
