"""Estimate where a scene's colour camera sits relative to its depth camera, from frames with poses.

For pairs of frames `--gap` apart, each frame's colour is registered into its depth camera
(`panotaichi.io.registration.register_color`) with a candidate colour camera; the depth pixels
of the first frame are carried into the second by the dataset's poses, and where the second
frame's depth sees the same point (within 5 cm) the two registered colours are compared. The
candidate (one focal length, principal point, x/y offset) that makes them agree best is found by
a grid over focal length and x offset (a shift of the principal point and a sideways offset
nearly trade off at room depths, so a descent from the depth camera stalls halfway), then
coordinate descent. Prints the error before and after.

    .venv/bin/python tools/calibrate_color.py ../shared/data/7scenes-redkitchen
"""

import argparse
import sys
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from panotaichi.config import ReaderConfig  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.io import open_scene  # noqa: E402
from panotaichi.io.registration import ColorCamera, register_color  # noqa: E402

NAMES = ("f", "cx", "cy", "offset x", "offset y")


def pair_points(a, b, K, samples: int, rng):
    """Depth pixels of frame a seen unoccluded by frame b: (u_a, v_a, u_b, v_b) float32 arrays."""
    v, u = np.nonzero(a.depth > 0)
    pick = rng.choice(len(u), min(samples, len(u)), replace=False)
    u, v = u[pick], v[pick]
    z = a.depth[v, u].astype(np.float64)
    X = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], 1)
    T = np.linalg.inv(b.pose_gt) @ a.pose_gt
    Y = X @ T[:3, :3].T + T[:3, 3]
    ub, vb = Y[:, 0] / Y[:, 2] * K.fx + K.cx, Y[:, 1] / Y[:, 2] * K.fy + K.cy
    ib, jb = np.round(ub).astype(int), np.round(vb).astype(int)
    inside = (Y[:, 2] > 0.1) & (ib >= 0) & (ib < K.width) & (jb >= 0) & (jb < K.height)
    seen = np.zeros(len(u), bool)
    seen[inside] = np.abs(b.depth[jb[inside], ib[inside]] - Y[inside, 2]) < 0.05
    return [np.asarray(c[seen], np.float32) for c in (u, v, ub, vb)]


def sample(img, u, v):
    return cv2.remap(img, u[:, None], v[:, None], cv2.INTER_LINEAR)[:, 0].astype(np.float32) / 255


def error(p, pairs, K) -> float:
    cam = ColorCamera(p[0], p[0], p[1], p[2], (p[3], p[4], 0.0))
    total, n = 0.0, 0
    for a, b, (ua, va, ub, vb) in pairs:
        ca = register_color(a.color, a.depth, K, cam)
        cb = register_color(b.color, b.depth, K, cam)
        d = np.abs(sample(ca, ua, va) - sample(cb, ub, vb)).mean(1)
        total, n = total + float(d.sum()), n + len(d)
    return total / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--pairs", type=int, default=10, help="frame pairs spread over the sequence")
    ap.add_argument("--gap", type=int, default=15, help="frames between the two of a pair")
    ap.add_argument("--samples", type=int, default=20000, help="depth pixels per pair")
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args()
    try:
        scene = open_scene(args.scene, ReaderConfig(register_color=False, prefetch=0))
    except UserError as e:
        sys.exit(f"calibrate_color: {e}")
    if not scene.has_poses or len(scene) <= args.gap:
        sys.exit(f"{args.scene}: need poses and more than --gap = {args.gap} frames")
    K, rng = scene.intrinsics, np.random.default_rng(0)
    starts = np.linspace(0, len(scene) - 1 - args.gap, args.pairs).round().astype(int)
    pairs = []
    for i in starts:
        a, b = scene.frame(int(i)), scene.frame(int(i) + args.gap)
        pairs.append((a, b, pair_points(a, b, K, args.samples, rng)))
    start = error(np.array([K.fx, K.cx, K.cy, 0.0, 0.0]), pairs, K)
    grid = [
        np.array([K.fx * s, K.cx, K.cy, x, 0.0])
        for s in np.linspace(0.8, 1.2, 21)
        for x in np.linspace(-0.05, 0.05, 11)
    ]
    best, p = min(((error(q, pairs, K), tuple(q)) for q in grid))
    p = np.array(p)
    step = np.array([K.fx * 0.01, 2.0, 2.0, 0.005, 0.005])
    for r in range(args.rounds):
        for k in range(len(p)):
            for s in (-1.0, 1.0):
                while True:  # walk along this parameter while it helps
                    q = p.copy()
                    q[k] += s * step[k]
                    e = error(q, pairs, K)
                    if e >= best:
                        break
                    p, best = q, e
        step /= 2
        print(f"round {r + 1}: error {best:.4f}  " + "  ".join(f"{n} {v:.4g}" for n, v in zip(NAMES, p)))
    print(
        f"mean colour difference (0-1) of {sum(len(x[2][0]) for x in pairs)} point pairs: "
        f"{start:.4f} as stored -> {best:.4f} registered"
    )


if __name__ == "__main__":
    main()
