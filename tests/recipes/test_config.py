from dataclasses import dataclass, field
from typing import Literal

import pytest

from torchrl_goalplan.recipes.config import ConfigError, RecipeConfig, parse_overrides


@dataclass
class Demo(RecipeConfig):
    steps: int = 100
    "Gradient steps."
    lr: float = 3e-4
    "Adam learning rate."
    cells: tuple[int, ...] = (256, 256)
    "Hidden widths of the MLPs."
    task: str = "reach-v3"
    "Task id."
    mode: Literal["exact", "threshold"] = "exact"
    "Goal indicator."
    noise: tuple[float, ...] | None = None
    "Per-dim noise std (None: the policy's default)."
    relative: bool = True
    "Feed the goal relative to the hand."

    presets = {"quick": {"steps": 5, "cells": [32, 32]}, "paper": {"steps": 20000}}

    def validate(self):
        if self.steps < 0:
            raise ConfigError(f"steps must be >= 0, got {self.steps}")


def test_defaults_preset_yaml_and_overrides_in_order(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("steps: 7\nlr: 0.01\nmode: threshold\n")
    cfg = Demo.from_sources(preset="quick", yaml_path=path, overrides=["--lr", "0.5"])
    assert cfg.steps == 7 and cfg.cells == (32, 32) and cfg.lr == 0.5
    assert cfg.mode == "threshold" and cfg.task == "reach-v3"


def test_overrides_convert_every_field_type():
    cfg = Demo.from_sources(
        overrides=[
            "--cells", "8", "16", "--noise", "0.1", "0.2", "--no-relative", "--task=push-v3",
            "--lr", "-1e-3",
        ]
    )  # fmt: skip
    assert cfg.cells == (8, 16) and cfg.noise == (0.1, 0.2) and cfg.relative is False
    assert cfg.task == "push-v3" and cfg.lr == -1e-3
    assert Demo.from_sources(overrides=["--noise", "none"]).noise is None
    assert Demo.from_sources(overrides=["--relative"]).relative is True
    assert Demo.from_sources(overrides={"relative": "false"}).relative is False


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--stpes", "3"], r"no field 'stpes' \(did you mean \['steps'\]\?\)"),
        (["--steps", "3.5"], "steps: '3.5' is not int"),
        (["--steps", "1", "2"], "steps: takes one value"),
        (["--mode", "soft"], r"'soft' is not one of \['exact', 'threshold'\]"),
        (["--relative", "maybe"], "not a boolean"),
        (["--steps", "-1"], "steps must be >= 0"),
        (["3"], "comes before any --key"),
    ],
)
def test_bad_values_name_the_field(argv, match):
    with pytest.raises(ConfigError, match=match):
        Demo.from_sources(overrides=argv)


def test_bad_sources(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset 'fast'.*'paper', 'quick'"):
        Demo.from_sources(preset="fast")
    with pytest.raises(ConfigError, match="does not exist"):
        Demo.from_sources(yaml_path=tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        Demo.from_sources(yaml_path=bad)
    broken = tmp_path / "broken.yaml"
    broken.write_text("steps: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        Demo.from_sources(yaml_path=broken)
    typo = tmp_path / "typo.yaml"
    typo.write_text("lrr: 1\n")
    with pytest.raises(ConfigError, match=f"{typo}: Demo has no field 'lrr'"):
        Demo.from_sources(yaml_path=typo)


def test_yaml_round_trip(tmp_path):
    cfg = Demo.from_sources(preset="quick", overrides=["--noise", "0.3"])
    path = tmp_path / "cfg.yaml"
    path.write_text(cfg.to_yaml())
    assert Demo.from_sources(yaml_path=path) == cfg


def test_help_lists_every_field_with_its_doc_type_and_default():
    text = Demo.help_text()
    for name, doc in Demo.field_docs().items():
        assert f"--{name.replace('_', '-')} " in text and doc in text
    assert set(Demo.field_docs()) == {f for f in Demo.field_types()}
    assert "--cells int ... (default: [256, 256])" in text
    assert "--mode {exact, threshold}" in text
    assert "presets: paper, quick" in text


def test_parse_overrides_negative_numbers_are_values():
    assert parse_overrides(["--lr", "-3", "--x=-2", "--flag"]) == {
        "lr": ["-3"],
        "x": ["-2"],
        "flag": ["true"],
    }


@dataclass
class WithMapping(RecipeConfig):
    kwargs: dict = field(default_factory=dict)
    "Policy keyword arguments."


def test_mapping_fields_from_pairs_yaml_and_files(tmp_path):
    cfg = WithMapping.from_sources(overrides=["--kwargs", "epsilon=0.5", "name=a"])
    assert cfg.kwargs == {"epsilon": 0.5, "name": "a"}
    assert WithMapping.from_sources(overrides=["--kwargs", "{std: [0.1, 0.2]}"]).kwargs == {
        "std": [0.1, 0.2]
    }
    path = tmp_path / "m.yaml"
    path.write_text("kwargs: {epsilon: 0.25}\n")
    assert WithMapping.from_sources(yaml_path=path).kwargs == {"epsilon": 0.25}
    with pytest.raises(ConfigError, match="is not key=value"):
        WithMapping.from_sources(overrides=["--kwargs", "epsilon"])


def test_a_renamed_field_loads_under_its_former_name_with_a_warning():
    """Saved runs, YAML files and command lines that use a former field name keep working."""

    @dataclass
    class Renamed(RecipeConfig):
        value_lr: float = 1e-3
        "Learning rate of the value."
        renamed = {"lr_value": "value_lr"}

    with pytest.warns(DeprecationWarning, match="'lr_value' is now 'value_lr'"):
        cfg = Renamed.from_sources(overrides=["--lr-value", "0.5"])
    assert cfg.value_lr == 0.5
    with pytest.warns(DeprecationWarning):
        assert Renamed.from_dict({"lr_value": 0.25}).value_lr == 0.25
    with pytest.raises(ConfigError, match="has no field 'lr_valeu'"):
        Renamed.from_dict({"lr_valeu": 0.25})
