"""Time the mapping loss's SSIM forward + backward on one image pair (median of --calls calls).

    .venv/bin/python tools/bench_losses.py [--size 320x240] [--calls 40]

The target's moments are kept, as mapping keeps them per keyframe (`View.ssim_target`). Compare
two versions of the code by running each tree's copy of this, alternating, in the same period.
"""

import argparse
import statistics
import time

import torch

from panotaichi.slam.losses import ssim, ssim_target


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--calls", type=int, default=40)
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    g = torch.Generator().manual_seed(0)
    b = torch.rand(h, w, 3, generator=g)
    target = ssim_target(b)
    a = (b + 0.1 * torch.rand(h, w, 3, generator=g)).clamp(0, 1).requires_grad_(True)
    times = []
    for _ in range(args.calls + 1):  # the first call warms up
        t0 = time.perf_counter()
        ssim(a, b, target=target).backward()
        times.append(time.perf_counter() - t0)
    print(f"ssim {w}x{h} forward + backward: {1000 * statistics.median(times[1:]):.2f} ms (median of {args.calls})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
