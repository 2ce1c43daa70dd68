"""Gymnasium-level goal-conditioned adapters, one per simulator family.

Each adapter wraps a raw simulator env and exposes the same Dict observation (the keys of
``docs/conventions.md``): float32 ``observation`` (goal excluded), ``achieved_goal``,
``desired_goal``, ``proprio`` and, with pixels, uint8 ``pixels`` and ``goal_pixels``. The reward
is 1.0 when the goal is reached and 0.0 otherwise, ``info["is_success"]`` says the same, and the
adapter owns the episode length (inner time limits are lifted).

The modules: :mod:`~torchrl_goalplan.envs.adapters.base` (:class:`GoalEnvAdapter`, the shared
observation, reward, goal-image and test-goal logic),
:mod:`~torchrl_goalplan.envs.adapters.metaworld`,
:mod:`~torchrl_goalplan.envs.adapters.robotics` (Fetch, the gymnasium-robotics mazes, any
declared ``GoalEnv``), :mod:`~torchrl_goalplan.envs.adapters.ogbench`, and
:mod:`~torchrl_goalplan.envs.adapters.build` (:func:`make_goal_env`, which picks the family).
"""

from torchrl_goalplan.envs.adapters.base import GoalEnvAdapter
from torchrl_goalplan.envs.adapters.build import make_goal_env
from torchrl_goalplan.envs.adapters.metaworld import (
    METAWORLD_CAMERA,
    MetaWorldGoalEnv,
    MetaWorldResetConfig,
    default_metaworld_reset_config,
)
from torchrl_goalplan.envs.adapters.ogbench import OGBenchCubeGoalEnv, OGBenchMazeGoalEnv
from torchrl_goalplan.envs.adapters.robotics import (
    FETCH_CAMERA,
    AntMazeGoalEnv,
    FetchGoalEnv,
    PointMazeGoalEnv,
    RoboticsGoalEnv,
)

__all__ = [
    "GoalEnvAdapter",
    "MetaWorldGoalEnv",
    "FetchGoalEnv",
    "PointMazeGoalEnv",
    "AntMazeGoalEnv",
    "RoboticsGoalEnv",
    "OGBenchMazeGoalEnv",
    "OGBenchCubeGoalEnv",
    "MetaWorldResetConfig",
    "default_metaworld_reset_config",
    "make_goal_env",
    "METAWORLD_CAMERA",
    "FETCH_CAMERA",
]
