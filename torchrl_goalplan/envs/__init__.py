"""Goal-conditioned environments: task table, gymnasium adapters, ``make_env``, test goals.

Import order matters: torch / torchrl are imported here before anything creates a MuJoCo GL
context.
"""

import torch  # noqa: F401  (import before MuJoCo creates a GL context)
import torchrl  # noqa: F401

from torchrl_goalplan.envs.adapters import (
    AntMazeGoalEnv,
    FetchGoalEnv,
    GoalEnvAdapter,
    MetaWorldGoalEnv,
    MetaWorldResetConfig,
    OGBenchCubeGoalEnv,
    OGBenchMazeGoalEnv,
    PointMazeGoalEnv,
    RoboticsGoalEnv,
    default_metaworld_reset_config,
    make_goal_env,
)
from torchrl_goalplan.envs.factory import SuccessInfoReader, make_env
from torchrl_goalplan.envs.goal_sets import (
    generate_test_goals,
    load_test_goals,
    save_test_goals,
)
from torchrl_goalplan.envs.tasks import (
    TASKS,
    TaskSpec,
    get_task,
    goal_distance,
    list_tasks,
    register_task,
    success_fn,
)

__all__ = [
    "TASKS",
    "TaskSpec",
    "get_task",
    "list_tasks",
    "register_task",
    "success_fn",
    "goal_distance",
    "make_env",
    "SuccessInfoReader",
    "make_goal_env",
    "GoalEnvAdapter",
    "MetaWorldGoalEnv",
    "FetchGoalEnv",
    "PointMazeGoalEnv",
    "AntMazeGoalEnv",
    "RoboticsGoalEnv",
    "OGBenchCubeGoalEnv",
    "OGBenchMazeGoalEnv",
    "MetaWorldResetConfig",
    "default_metaworld_reset_config",
    "generate_test_goals",
    "save_test_goals",
    "load_test_goals",
]
