"""Config values out of range are refused in one line, wherever they come from."""

import pytest

from panotaichi.config import load_config
from panotaichi.errors import ConfigError


def test_defaults_and_presets_are_valid():
    for preset in ("replica", "tum", "7scenes", "scannet", "mcap"):
        load_config(preset=preset)


@pytest.mark.parametrize("over, said", [
    ({"tracking": {"iterations": -5}}, "tracking.iterations = -5: must be at least 0"),
    ({"eval": {"eval_every": 0}}, "eval.eval_every = 0: must be at least 1"),
    ({"mapping": {"window": 0}}, "mapping.window = 0: must be at least 1"),
    ({"segment": {"confidence": 1.5}}, "segment.confidence = 1.5: must lie in [0, 1]"),
])
def test_out_of_range_values(over, said, tmp_path):
    with pytest.raises(ConfigError) as e:
        load_config(overrides=over)
    assert str(e.value) == said
    (sec, vals), = over.items()
    (key, value), = vals.items()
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
