"""Helpers the test files share: test doubles of the stages (fakes.py), kernel test scenes
(kernel_scenes.py), scenes written in every file layout (scene_files.py)."""

# `panotaichi stream` options for runs that must be quick rather than good.
FAST = [
    "--arch",
    "cpu",
    "--no-progress",
    "--set",
    "tracking.iterations=4",
    "--set",
    "mapping.iterations=4",
    "--set",
    "mapping.window=2",
    "--set",
    "record.renders_every=1",
]
