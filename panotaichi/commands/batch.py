"""`panotaichi batch SCENE_DIR...`: one `stream` per scene as Ray tasks, then a results table and plot."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from panotaichi.errors import UserError

DESCRIPTION = """\
Run `panotaichi stream` on many scenes at once: each scene is one Ray task that runs a whole
stream (with --eval where the scene has ground truth) in a process of its own, asking Ray for
--cpus-per-run CPUs and --gpus-per-run GPUs. --ray auto starts a local Ray on this machine;
an address joins a cluster made with `ray start` (the scenes, DIR and panotaichi must then be
at the same paths on every node, e.g. a shared file system).

  DIR/<scene>/         the scene's run folder (what `stream --out` writes) and its stream.log
  DIR/summary.csv      per scene: status, frames, s/frame, ATE, PSNR, SSIM, depth L1, PQ, SQ,
                       RQ, mIoU, scene-level PQ, wall time, the one-line error; a last row
                       `mean` over the complete scenes
  DIR/summary.md       the same as a Markdown table
  DIR/summary.png      a bar chart per metric, a bar per scene: which scenes went wrong

A scene that fails does not stop the others: its row says failed, with the error, and its run
folder keeps what it did. Running the same command again skips the scenes whose run is complete
and resumes the others (`stream --resume`). Ctrl-C stops the running scenes as Ctrl-C stops a
stream (each writes its checkpoint), writes the summary and says what finished.

Input is checked before anything runs: a path that is not a scene, a bad --set or --config,
an unreachable cluster or a missing `batch` extra is one line and nothing starts.
The stream options below are passed on to every scene's stream; --threads defaults to
--cpus-per-run, and Taichi's workers are not pinned to cores when runs share a node."""


def add_parser(subparsers) -> None:
    from panotaichi.commands.stream import add_run_options

    p = subparsers.add_parser(
        "batch",
        help="run stream on many scenes at once on Ray (local or a cluster), with a results table and plot",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenes", nargs="*", metavar="SCENE_DIR", help="scene folders (or .mcap files)")
    p.add_argument(
        "--list",
        metavar="FILE",
        default=None,
        help="also the scenes in FILE, one path a line (relative to the current folder; # comments)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="where the run folders and the summary go (default: recordings/batch-<YYYYmmdd-HHMMSS>; "
        "pass the same DIR again to skip complete scenes and resume the rest)",
    )
    p.add_argument(
        "--ray",
        metavar="auto|ADDRESS",
        default="auto",
        help="auto: start a local Ray on this machine, stopped at the end (default); HOST:PORT or "
        "ray://HOST:PORT: join that running cluster",
    )
    p.add_argument(
        "--cpus-per-run",
        type=float,
        default=1,
        metavar="N",
        help="CPU cores Ray reserves for each scene, and its Taichi threads (default: 1)",
    )
    p.add_argument(
        "--gpus-per-run",
        type=float,
        default=0,
        metavar="G",
        help="GPUs Ray reserves for each scene (default: 0; 1 on a GPU cluster)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the line per scene stays)")
    before = set(p._actions)
    add_run_options(p)
    p.set_defaults(func=run, stream_options=[a for a in p._actions if a not in before])


def forwarded(args: argparse.Namespace) -> list[str]:
    """The stream options given on the command line, as stream arguments again."""
    out: list[str] = []
    for action in args.stream_options:
        value, flag = getattr(args, action.dest), action.option_strings[0]
        if value is None or value is False or value == action.default:
            continue
        if value is True:
            out.append(flag)
        elif isinstance(value, list):
            for item in value:
                out += [flag, str(item)]
        else:
            out += [flag, str(value)]
    return out


def _check_scene(parser, scene: Path, options: list[str]) -> tuple[bool, str]:
    """(has ground truth, error) of one scene under the stream options: the stream command's
    own config and reader, so what would fail at its start fails here."""
    from panotaichi.commands.stream import build_config
    from panotaichi.io import open_scene

    try:
        args = parser.parse_args(["stream", str(scene), "--out", "-", *options])
        cfg = build_config(args)
        with open_scene(scene, cfg.reader, pseudo_labels=False) as s:
            s.check_poses()
            return s.has_poses or s.has_gt_labels, ""
    except UserError as e:
        return False, str(e)


def plan_jobs(args: argparse.Namespace, out: Path, batch_id: str):
    """The Job of every scene still to run, and every scene's (name, path, state); UserError
    (one line) for bad input, before anything starts."""
    from panotaichi.batch.plan import COMPLETE, Job, read_list, run_names, run_state, unique_scenes
    from panotaichi.cli import build_parser

    paths = list(args.scenes) + (read_list(args.list) if args.list else [])
    scenes = unique_scenes(paths)
    if not scenes:
        raise UserError("no scenes: give SCENE_DIR arguments or --list FILE")
    if args.cpus_per_run <= 0 or args.gpus_per_run < 0:
        raise UserError("--cpus-per-run must be above 0 and --gpus-per-run at least 0")
    options = forwarded(args)
    names = run_names(scenes)
    parser = build_parser()
    checked = [_check_scene(parser, s, options) for s in scenes]
    bad = [(s, err) for s, (_, err) in zip(scenes, checked) if err]
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise UserError(f"{len(bad)} of {len(scenes)} scenes cannot run, nothing started: {bad[0][1]}{more}")
    plan, jobs = [], []
    for scene, name, (has_gt, _) in zip(scenes, names, checked):
        run_dir = (out / name).absolute()
        state = run_state(run_dir)
        plan.append((name, scene, run_dir, state))
        if state != COMPLETE:
            jobs.append(
                Job(
                    name=name,
                    scene=str(scene),
                    run_dir=str(run_dir),
                    mode=state,
                    evaluate=has_gt,
                    options=tuple(options),
                    cpus=args.cpus_per_run,
                    gpus=args.gpus_per_run,
                    batch_id=batch_id,
                )
            )
    return plan, jobs


def _line(name: str, result: dict) -> str:
    m = result.get("metrics") or {}
    if result["status"] != "complete":
        return f"{name}: {result['status']}: {result.get('error', '')}"
    ev = m.get("eval") or {}
    bits = [f"{m.get('frames')} frames"]
    if m.get("fps"):
        bits.append(f"{1 / m['fps']:.2f} s/frame")
    for key, label, unit in (
        ("ate_rmse_cm", "ATE", " cm"),
        ("psnr", "PSNR", " dB"),
        ("pq", "PQ", ""),
        ("miou", "mIoU", ""),
    ):
        if isinstance(ev.get(key), (int, float)):
            bits.append(f"{label} {ev[key]:.2f}{unit}")
    bits.append(f"wall {result['wall_s']:.0f} s")
    return f"{name}: complete: " + ", ".join(bits)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from panotaichi.batch import summary
    from panotaichi.batch.plan import COMPLETE, read_metrics
    from panotaichi.batch.driver import check_resources, connect, import_ray, run_jobs, shutdown

    out = Path(args.out) if args.out else Path("recordings") / f"batch-{time.strftime('%Y%m%d-%H%M%S')}"
    batch_id = f"{time.time():.6f}"
    plan, jobs = plan_jobs(args, out, batch_id)
    import_ray()
    skipped = [name for name, _, _, state in plan if state == COMPLETE]

    rows: dict[str, dict] = {}
    for name, _, run_dir, state in plan:
        if state == COMPLETE:
            rows[name] = summary.row(
                name, "complete", read_metrics(run_dir), this_batch="skipped", run_dir=str(run_dir)
            )
        else:
            rows[name] = summary.row(name, "not started", None, this_batch=state, run_dir=str(run_dir))
    title = f"panotaichi batch {out}"

    def write_tables():
        ordered = [rows[name] for name, *_ in plan]
        summary.write_csv(out / "summary.csv", ordered)
        summary.write_markdown(out / "summary.md", ordered, title)

    def on_result(job, result):
        rows[job.name] = summary.row(
            job.name,
            result["status"],
            result.get("metrics"),
            this_batch=job.mode,
            wall_s=result.get("wall_s"),
            error=result.get("error", ""),
            run_dir=job.run_dir,
        )
        tqdm.write(_line(job.name, result), file=sys.stderr)
        write_tables()

    interrupted = False
    if skipped:
        print(
            f"panotaichi batch: {len(skipped)} of {len(plan)} scenes complete already, skipped: {', '.join(skipped)}",
            file=sys.stderr,
        )
    started = connect(args.ray) if jobs else False
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if started:
            shutdown()
        raise UserError(f"cannot create the batch folder ({e.strerror or e})", out) from None
    write_tables()
    if jobs:
        try:
            cluster = check_resources(args.cpus_per_run, args.gpus_per_run)
            print(
                f"panotaichi batch: {len(jobs)} scenes on Ray ({cluster}; each run {args.cpus_per_run:g} CPU, "
                f"{args.gpus_per_run:g} GPU) -> {out}",
                file=sys.stderr,
            )
            _, interrupted = run_jobs(
                jobs, on_result, done0=len(skipped), total=len(plan), progress=not args.no_progress
            )
        finally:
            if started:
                shutdown()
    write_tables()
    ordered = [rows[name] for name, *_ in plan]
    try:
        summary.write_plot(out / "summary.png", ordered, title)
    except ImportError as e:
        print(
            f"panotaichi batch: warning: no summary.png, matplotlib is missing ({e}): pip install matplotlib",
            file=sys.stderr,
        )
    complete = [r["scene"] for r in ordered if r["status"] == "complete"]
    others = [r for r in ordered if r["status"] != "complete"]
    print(
        f"{len(complete)} of {len(ordered)} scenes complete; summary: {out / 'summary.md'} "
        f"({out / 'summary.csv'}, {out / 'summary.png'})"
    )
    for r in others:
        print(f"  {r['scene']}: {r['status']}" + (f": {r['error']}" if r["error"] else ""))
    if interrupted:
        print(
            f"panotaichi batch: stopped; finished: {', '.join(complete) or 'none'}. Run the same command "
            f"again to resume the rest",
            file=sys.stderr,
        )
        return 130
    return 0 if not others else 1
