"""Config values out of range are refused in one line, wherever they come from."""

import pytest

from panotaichi.config import load_config
from panotaichi.errors import ConfigError


def test_defaults_and_presets_are_valid():
    for preset in ("replica", "tum", "7scenes", "scannet", "mcap"):
        load_config(preset=preset)


@pytest.mark.parametrize(
    "over, said",
    [
        ({"tracking": {"iterations": -5}}, "tracking.iterations = -5: must be at least 0"),
        ({"eval": {"eval_every": 0}}, "eval.eval_every = 0: must be at least 1"),
        ({"mapping": {"window": 0}}, "mapping.window = 0: must be at least 1"),
        ({"segment": {"confidence": 1.5}}, "segment.confidence = 1.5: must lie in [0, 1]"),
    ],
)
def test_out_of_range_values(over, said, tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(overrides=over)
    assert str(e.value) == said
    ((sec, vals),) = over.items()
    ((key, value),) = vals.items()
    toml = tmp_path / "c.toml"
    toml.write_text(f"[{sec}]\n{key} = {value}\n")
    with pytest.raises(ConfigError, match=said.split(":")[0].replace(".", r"\.")):
        load_config(toml)


@pytest.mark.parametrize("layout, path", [("replica", "cpu-fast.toml"), ("7scenes", "cpu-fast-real.toml")])
def test_cpu_config_files_spell_out_the_cpu_budget(layout, path):
    from panotaichi.config import load_config
    from tests.conftest import ROOT

    budget = load_config(preset=layout, budget="cpu")
    both = load_config(ROOT / "configs" / path, preset=layout, budget="cpu")
    assert budget == both


def test_unknown_preset_is_refused():
    with pytest.raises(ConfigError, match=r"unknown preset 'kitti' \(known: replica, "):
        load_config(preset="kitti")


def test_retired_options_are_skipped_in_files_only(tmp_path):
    # a run folder's config.toml written before these options went away still loads (resume)
    toml = tmp_path / "config.toml"
    toml.write_text("[panoptic]\nweight_color = 1.0\nweight_depth = 1.0\niterations = 7\n[record]\nenabled = true\n")
    assert load_config(toml).panoptic.iterations == 7
    with pytest.raises(ConfigError, match="unknown option panoptic.weight_color"):
        load_config(overrides={"panoptic": {"weight_color": 1.0}})


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5])
def test_sample_tiles_must_be_a_positive_share(value):
    with pytest.raises(ConfigError, match=r"panoptic.sample_tiles = .*: must lie in \(0, 1\]"):
        load_config(overrides={"panoptic": {"sample_tiles": value}})
