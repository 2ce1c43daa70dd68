"""Collection: behaviour policies, the collector that writes LeRobot datasets, reward-task data.

* :mod:`~torchrl_goalplan.data.collection.collect`: :func:`collect_dataset`, rollouts of a policy
  written as a LeRobot dataset (and the ``torchrl-goalplan collect`` command line).
* :mod:`~torchrl_goalplan.data.collection.policies`: :func:`make_policy`, behaviour policies by
  name.
* :mod:`~torchrl_goalplan.data.collection.maze_expert` and
  :mod:`~torchrl_goalplan.data.collection.scripted`: the maze waypoint controller, OGBench's
  oracle and the scripted Fetch expert.
* :mod:`~torchrl_goalplan.data.collection.reward_tasks`: SAC replay + random episodes of a
  gymnasium reward task (TAP's data).

May import :mod:`torchrl_goalplan.data.lerobot`, :mod:`torchrl_goalplan.envs`,
:mod:`torchrl_goalplan.agents` and the helpers (:mod:`torchrl_goalplan.training`,
``torchrl_goalplan._sampling``); never :mod:`~torchrl_goalplan.data.relabel` or
:mod:`~torchrl_goalplan.data.ogbench`.

Example:
    >>> from torchrl_goalplan.data.collection import POLICY_NAMES
    >>> "uniform" in POLICY_NAMES
    True
"""

from torchrl_goalplan.data.collection.collect import CollectionResult, collect_dataset
from torchrl_goalplan.data.collection.maze_expert import (
    MazeGeometry,
    MazeWaypointPolicy,
    OGBenchOraclePolicy,
)
from torchrl_goalplan.data.collection.policies import (
    POLICY_NAMES,
    CorrelatedNoisePolicy,
    UniformRandomPolicy,
    make_policy,
)
from torchrl_goalplan.data.collection.reward_tasks import (
    MixedDatasetResult,
    collect_random_episodes,
    make_mixed_reward_dataset,
    make_reward_env,
)
from torchrl_goalplan.data.collection.scripted import FetchScriptedExpert

__all__ = [
    "POLICY_NAMES",
    "CollectionResult",
    "CorrelatedNoisePolicy",
    "FetchScriptedExpert",
    "MazeGeometry",
    "MazeWaypointPolicy",
    "MixedDatasetResult",
    "OGBenchOraclePolicy",
    "UniformRandomPolicy",
    "collect_dataset",
    "collect_random_episodes",
    "make_mixed_reward_dataset",
    "make_policy",
    "make_reward_env",
]
