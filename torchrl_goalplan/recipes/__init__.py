"""The training engine under the recipes: configs, the training loop, checkpoints, the CLI.

A recipe is one algorithm's training (build, one update, evaluate) on top of
:mod:`torchrl_goalplan.recipes.engine`; :data:`RECIPES` names the registered ones, which the
``torchrl-goalplan train RECIPE`` command runs.
"""

import dataclasses
from collections.abc import Sequence
from pathlib import Path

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
from torchrl_goalplan.recipes.mbold_images import MBOLDImagesConfig, MBOLDImagesRecipe
from torchrl_goalplan.recipes.tap import TAPConfig, TAPRecipe
from torchrl_goalplan.recipes.tap_goal import TAPGoalConfig, TAPGoalRecipe

#: Recipe name -> class, for ``torchrl-goalplan train NAME``.
RECIPES: dict[str, type[Recipe]] = {
    cls.name: cls
    for cls in (
        GCBCRecipe,
        GOPlanRecipe,
        MBOLDRecipe,
        MBOLDImagesRecipe,
        TAPRecipe,
        TAPGoalRecipe,
    )  # fmt: skip
}


def get_recipe(name: str) -> type[Recipe]:
    """The recipe class called ``name``.

    Raises:
        ConfigError: for an unknown name, listing the known ones.
    """
    if name not in RECIPES:
        raise ConfigError(f"unknown recipe {name!r}; known recipes: {sorted(RECIPES)}")
    return RECIPES[name]


def load_run(
    run_dir: str | Path, step: int | None = None, methods: Sequence[str] | None = None
) -> Recipe:
    """The recipe of a finished (or stopped) run, rebuilt and restored from its newest checkpoint.

    Reads ``config.yaml`` of ``run_dir``, builds the recipe it names (the dataset is loaded from
    where the run found it) and loads the checkpoint: parameters, optimiser states and RNGs.
    This is what ``torchrl-goalplan eval`` evaluates, and the start of any analysis of a run.

    Args:
        run_dir: a run folder of ``torchrl-goalplan train``.
        step: restore the kept checkpoint of this step instead of the newest.
        methods: evaluate these of the recipe's methods instead of the config's ``methods``
            (e.g. a planner the run's own evaluation left out); checked by the config.

    Returns:
        The restored recipe (``recipe.step`` is the checkpoint's step).

    Raises:
        RunDirError: if the folder has no ``config.yaml`` or no checkpoint (of ``step``), or
            its ``dataset_root`` is not there (nothing is collected in its place).
        ConfigError: if the config names an unknown recipe or holds a bad value, or
            ``methods`` is given for a recipe without a choice of methods or names one it
            does not have.

    Examples:
        >>> try:
        ...     load_run("no/such/run")
        ... except RunDirError as err:
        ...     print(err)
        no/such/run has no config.yaml: not a run of torchrl-goalplan train
    """
    import yaml

    run_dir = Path(run_dir)
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise RunDirError(f"{run_dir} has no config.yaml: not a run of torchrl-goalplan train")
    saved = yaml.safe_load(path.read_text()) or {}
    recipe_cls = get_recipe(saved.pop("recipe", ""))
    if methods is not None:
        names = {f.name for f in dataclasses.fields(recipe_cls.config_cls)}
        if "methods" not in names:
            raise ConfigError(
                f"recipe {recipe_cls.name} has no choice of methods: it evaluates "
                f"{', '.join(getattr(recipe_cls, 'methods', ()) or ('nothing',))}"
            )
        repeated = sorted({m for m in methods if list(methods).count(m) > 1})
        if repeated:
            raise ConfigError(f"methods: {repeated} given more than once")
        # the run's own methods stay in the built recipe: they name the modules it trained
        own = list(saved.get("methods") or [])
        saved["methods"] = own + [m for m in methods if m not in own]
    cfg = recipe_cls.config_cls.from_dict({**saved, "run_dir": str(run_dir)}, source=str(path))
    root = getattr(cfg, "dataset_root", "")
    if root and not Path(root).exists():  # never collect a new dataset in its place
        raise RunDirError(
            f"{run_dir} was trained on the dataset {root}, which is not there (a relative path "
            f"is read from the current folder, {Path.cwd()}): run from the folder of the "
            "training, or fix dataset_root in its config.yaml"
        )
    recipe = recipe_cls(cfg)
    if restore(recipe, step, write=False) == 0:
        raise RunDirError(f"{run_dir} has no checkpoint")
    if methods is not None:
        recipe.cfg = dataclasses.replace(cfg, methods=tuple(methods))
    return recipe


__all__ = [
    "RECIPES",
    "ConfigError",
    "GCBCConfig",
    "GCBCRecipe",
    "GOPlanConfig",
    "GOPlanRecipe",
    "MBOLDConfig",
    "MBOLDImagesConfig",
    "MBOLDImagesRecipe",
    "MBOLDRecipe",
    "Recipe",
    "RecipeConfig",
    "RunDirError",
    "TAPConfig",
    "TAPGoalConfig",
    "TAPGoalRecipe",
    "TAPRecipe",
    "TrainConfig",
    "get_recipe",
    "load_run",
    "make_logger",
    "parse_overrides",
    "restore",
    "train",
]
