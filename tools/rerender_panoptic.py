"""A finished run's map, rendered again with other inference settings, and scored.

The command line of `panotaichi.pipeline.rerender`: loads RUN/checkpoint.pt, applies the --set
overrides to RUN/config.toml (inference settings: `panoptic.min_area`, `panoptic.stuff_radius`,
`panoptic.confidence_threshold`, ...; the training is not redone), renders every N-th frame's
panoptic labels at the run's poses into OUT/panoptic/ and prints their scores.

    .venv/bin/python tools/rerender_panoptic.py RUN SCENE --out /tmp/rr --set panoptic.stuff_radius=0
    .venv/bin/python tools/rerender_panoptic.py RUN SCENE --out /tmp/rr --per-class
"""

import argparse
import sys
from pathlib import Path

# tools/profile.py would shadow the standard library's `profile`, which torch.optim imports
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from panotaichi import backend  # noqa: E402
from panotaichi.errors import UserError  # noqa: E402
from panotaichi.eval.report import format_table  # noqa: E402
from panotaichi.pipeline.rerender import rerender  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder with checkpoint.pt and config.toml")
    ap.add_argument("scene", help="the scene the run was made on")
    ap.add_argument("--out", type=Path, required=True, help="folder for panoptic/ (replaced)")
    ap.add_argument("--eval-every", type=int, default=5, help="render and score every N-th frame")
    ap.add_argument("--per-class", action="store_true", help="also list every class's scores")
    ap.add_argument("--set", action="append", default=[], help="config override SECTION.FIELD=VALUE")
    args = ap.parse_args(argv)
    backend.init(arch="cpu")
    try:
        scores = rerender(args.run, args.scene, args.out, args.eval_every, args.set, args.per_class)
    except UserError as e:  # no checkpoint, a bad --set, a scene that does not open: one line
        raise SystemExit(f"error: {e}") from None
    print(format_table(scores))
    return 0


if __name__ == "__main__":
    sys.exit(main())
