"""`panotaichi render-mesh MESH TRAJ OUT_DIR`: an RGB-D sequence from a coloured mesh along a trajectory."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render-mesh",
        help="render an RGB-D sequence (Replica layout) from a vertex-coloured mesh along a camera-to-world trajectory",
        description="Render colour (interpolated vertex colours) and z-depth of MESH at every pose "
        "of TRAJ (traj.txt: one row-major camera-to-world 4x4 per line) into OUT_DIR in "
        "the Replica (NICE-SLAM) layout. The camera is the cam_params.json beside TRAJ "
        "or in its parent folder, else Replica's 1200x680, fx=fy=600.",
    )
    p.add_argument("mesh", metavar="MESH", help="triangle mesh with vertex colours (PLY, OBJ, ...)")
    p.add_argument("traj", metavar="TRAJ", help="traj.txt of camera-to-world poses")
    p.add_argument("out_dir", metavar="OUT_DIR")
    p.add_argument("--size", default=None, metavar="WxH", help="image size (intrinsics scaled to match)")
    p.add_argument("--frames", type=int, default=0, help="render only the first N poses (default: all)")
    p.add_argument(
        "--overwrite", action="store_true", help="replace the scene files in a non-empty OUT_DIR (default: refuse)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from panotaichi.synth.generate import parse_size
    from panotaichi.synth.mesh_render import render_mesh

    size = parse_size(args.size) if args.size else None
    out = render_mesh(args.mesh, args.traj, args.out_dir, size=size, frames=args.frames, overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
