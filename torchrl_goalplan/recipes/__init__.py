"""The training engine under the recipes: configs, the training loop, checkpoints, the CLI.

A recipe is one algorithm's training (build, one update, evaluate) on top of
:mod:`torchrl_goalplan.recipes.engine`; :data:`RECIPES` names the registered ones, which the
``torchrl-goalplan train RECIPE`` command runs.
"""

from torchrl_goalplan.recipes.config import ConfigError, RecipeConfig, parse_overrides
from torchrl_goalplan.recipes.engine import (
    Recipe,
    RunDirError,
    TrainConfig,
    make_logger,
    restore,
    train,
)
from torchrl_goalplan.recipes.gcbc import GCBCConfig, GCBCRecipe
from torchrl_goalplan.recipes.goplan import GOPlanConfig, GOPlanRecipe
from torchrl_goalplan.recipes.mbold import MBOLDConfig, MBOLDRecipe
from torchrl_goalplan.recipes.tap import TAPConfig, TAPRecipe

#: Recipe name -> class, for ``torchrl-goalplan train NAME``.
RECIPES: dict[str, type[Recipe]] = {
    cls.name: cls for cls in (GCBCRecipe, GOPlanRecipe, MBOLDRecipe, TAPRecipe)
}


def get_recipe(name: str) -> type[Recipe]:
    """The recipe class called ``name``.

    Raises:
        ConfigError: for an unknown name, listing the known ones.
    """
    if name not in RECIPES:
        raise ConfigError(f"unknown recipe {name!r}; known recipes: {sorted(RECIPES)}")
    return RECIPES[name]


__all__ = [
    "RECIPES",
    "ConfigError",
    "GCBCConfig",
    "GCBCRecipe",
    "GOPlanConfig",
    "GOPlanRecipe",
    "MBOLDConfig",
    "MBOLDRecipe",
    "Recipe",
    "RecipeConfig",
    "RunDirError",
    "TAPConfig",
    "TAPRecipe",
    "TrainConfig",
    "get_recipe",
    "make_logger",
    "parse_overrides",
    "restore",
    "train",
]
