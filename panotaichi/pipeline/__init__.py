"""The threaded tracking -> mapping -> lifting -> recording pipeline and its run folder.

`run(scene_dir, cfg, run_dir)` is the only driver; `cfg.pipeline.sequential` runs the same stage
objects in one thread.
"""

from panotaichi.pipeline.run import run
from panotaichi.pipeline.runner import Runner, StageError

__all__ = ["Runner", "StageError", "run"]
