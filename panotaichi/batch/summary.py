"""A batch's results: DIR/summary.csv, DIR/summary.md and DIR/summary.png.

One row per scene, in the order given, whatever became of it; the averages are over the scenes
whose run is complete. The plot uses matplotlib (Agg, no display): it writes a static PNG on a
headless node with no browser or server, its wheels exist wherever panotaichi installs, and a
bar chart per metric is a few lines of it. It is imported only here.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

from panotaichi.atomic import replacing, write_bytes


@dataclass(frozen=True)
class Column:
    key: str  # CSV header
    title: str  # Markdown header and plot title
    fmt: str  # Markdown format of a number
    plot: bool = True
    lower_better: bool = False  # said in the plot's panel title


COLUMNS = (
    Column("frames", "frames", "{:d}", plot=False),
    Column("s_per_frame", "s/frame", "{:.2f}", lower_better=True),
    Column("ate_cm", "ATE cm", "{:.2f}", lower_better=True),
    Column("psnr_db", "PSNR dB", "{:.2f}"),
    Column("ssim", "SSIM", "{:.4f}"),
    Column("depth_l1_cm", "depth L1 cm", "{:.2f}", lower_better=True),
    Column("pq", "PQ", "{:.1f}"),
    Column("sq", "SQ", "{:.1f}", plot=False),
    Column("rq", "RQ", "{:.1f}", plot=False),
    Column("miou", "mIoU", "{:.1f}"),
    Column("pq_scene", "scene PQ", "{:.1f}"),
)
# metrics.json's eval keys of the columns
EVAL_KEYS = {
    "ate_cm": "ate_rmse_cm",
    "psnr_db": "psnr",
    "ssim": "ssim",
    "depth_l1_cm": "depth_l1_cm",
    "pq": "pq",
    "sq": "sq",
    "rq": "rq",
    "miou": "miou",
    "pq_scene": "pq_scene",
}


def row(
    name: str,
    status: str,
    metrics: dict | None,
    *,
    this_batch: str,
    wall_s: float | None = None,
    error: str = "",
    run_dir: str = "",
) -> dict:
    """A summary row from a run's metrics.json (None: the run wrote none)."""
    m = metrics or {}
    ev = m.get("eval") or {}
    r = {
        "scene": name,
        "status": status,
        "this_batch": this_batch,
        "frames": m.get("frames"),
        "s_per_frame": 1.0 / m["fps"] if m.get("fps") else None,
        "wall_s": None if wall_s is None else round(wall_s, 1),
        "error": error,
        "run_dir": run_dir,
    }
    for col, key in EVAL_KEYS.items():
        v = ev.get(key)
        r[col] = float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None
    return r


def means(rows: list[dict]) -> dict:
    """The mean of every number column over the complete rows (None where none has it)."""
    done = [r for r in rows if r["status"] == "complete"]
    out = {}
    for c in COLUMNS:
        vals = [r[c.key] for r in done if r.get(c.key) is not None]
        out[c.key] = sum(vals) / len(vals) if vals else None
    return out


def write_csv(path: Path, rows: list[dict]) -> None:
    """Per-scene rows, then one row `mean` (scene) with the averages over the complete scenes."""
    header = ["scene", "status", *(c.key for c in COLUMNS), "wall_s", "this_batch", "error", "run_dir"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r.get(k) is None else r[k] for k in header})
    avg = means(rows)
    n = sum(r["status"] == "complete" for r in rows)
    w.writerow(
        {"scene": "mean", "status": f"{n} complete", **{k: "" if v is None else round(v, 6) for k, v in avg.items()}}
    )
    write_bytes(path, buf.getvalue().encode())


def _cell(c: Column, v) -> str:
    if v is None:
        return "-"
    return c.fmt.format(int(round(v)) if c.fmt == "{:d}" else v)


def markdown(rows: list[dict]) -> str:
    head = ["scene", "status", *(c.title for c in COLUMNS), "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        status = r["status"] + (" (skipped: done before)" if r.get("this_batch") == "skipped" else "")
        wall = "-" if r.get("wall_s") is None else f"{r['wall_s']:.0f}"
        lines.append("| " + " | ".join([r["scene"], status, *(_cell(c, r.get(c.key)) for c in COLUMNS), wall]) + " |")
    n = sum(r["status"] == "complete" for r in rows)
    avg = means(rows)
    lines.append(
        "| " + " | ".join([f"**mean of {n} complete**", "", *(_cell(c, avg[c.key]) for c in COLUMNS), ""]) + " |"
    )
    errors = [r for r in rows if r.get("error")]
    if errors:
        lines += ["", "Not complete:", ""] + [f"- {r['scene']} ({r['status']}): {r['error']}" for r in errors]
    lines += [
        "",
        "s/frame: the stream's own seconds per frame (its last invocation, for a resumed run); wall s: "
        "the whole stream process, start-up and evaluation included. ATE, depth L1 in cm; PQ, SQ, RQ, "
        "mIoU, scene PQ in %.",
    ]
    return "\n".join(lines) + "\n"


def write_markdown(path: Path, rows: list[dict], title: str) -> None:
    write_bytes(path, (f"# {title}\n\n" + markdown(rows)).encode())


def write_plot(path: Path, rows: list[dict], title: str) -> None:
    """One horizontal bar chart per metric, a bar per scene (complete: blue; otherwise a red
    label where its bar would be), the mean over complete scenes as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c for c in COLUMNS if c.plot]
    ncol = 4
    nrow = math.ceil(len(cols) / ncol)
    height = max(2.2, 0.28 * len(rows) + 1.2)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, height * nrow), squeeze=False, sharey=True)
    names = [r["scene"] for r in rows]
    ys = list(range(len(rows)))
    avg = means(rows)
    for ax, c in zip(axes.flat, cols):
        vals = [r.get(c.key) if r["status"] == "complete" else None for r in rows]
        ax.barh(ys, [0 if v is None else v for v in vals], color="tab:blue")
        for y, (v, r) in enumerate(zip(vals, rows)):
            if v is None:
                ax.text(
                    0,
                    y,
                    f" {r['status']}" if r["status"] != "complete" else " -",
                    va="center",
                    color="tab:red" if r["status"] != "complete" else "grey",
                    fontsize=8,
                )
        if avg[c.key] is not None:
            ax.axvline(avg[c.key], color="black", linestyle="--", linewidth=1)
        ax.set_title(f"{c.title} ({'lower' if c.lower_better else 'higher'} is better)", fontsize=10)
        ax.grid(axis="x", alpha=0.3)
        ax.tick_params(axis="y", labelsize=8)
    for ax in list(axes.flat)[len(cols) :]:
        ax.axis("off")
    axes[0][0].set_yticks(ys, names)
    axes[0][0].invert_yaxis()
    fig.suptitle(f"{title} (dashed: mean of the complete scenes)", fontsize=11)
    fig.tight_layout()
    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
