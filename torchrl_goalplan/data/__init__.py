"""Offline data: LeRobot and OGBench files, collection, goal relabelling.

Everything public is re-exported here, flat (``from torchrl_goalplan.data import ...``); the
subpackages hold one concern each:

* :mod:`torchrl_goalplan.data.lerobot`: LeRobot v3.0 datasets, the schema, writer and reader.
* :mod:`torchrl_goalplan.data.ogbench`: OGBench's ``.npz`` files, read, written, converted.
* :mod:`torchrl_goalplan.data.collection`: behaviour policies and the collector.
* :mod:`torchrl_goalplan.data.relabel`: the goal-relabelling buffer, strategies and chunks.

:class:`SACConfig`, :func:`make_sac_actor` and :func:`train_sac` live in
:mod:`torchrl_goalplan.agents` and are re-exported here.

Example:
    >>> from torchrl_goalplan import data
    >>> data.load_lerobot_dataset is data.lerobot.load_lerobot_dataset
    True
"""

from torchrl_goalplan.agents import SACConfig, make_sac_actor, train_sac
from torchrl_goalplan.compat import register_dataset as _compat_register
from torchrl_goalplan.data.collection import (
    POLICY_NAMES,
    CollectionResult,
    CorrelatedNoisePolicy,
    MazeGeometry,
    MazeWaypointPolicy,
    MixedDatasetResult,
    OGBenchOraclePolicy,
    UniformRandomPolicy,
    collect_dataset,
    collect_random_episodes,
    make_mixed_reward_dataset,
    make_policy,
    make_reward_env,
)
from torchrl_goalplan.data.lerobot import (
    DEFAULT_KEY_MAP,
    SIDECAR_PATH,
    LeRobotDatasetError,
    LeRobotWriter,
    features_from_tensordict,
    load_lerobot_dataset,
    make_replay_buffer,
    normalize_key_map,
    read_sidecar,
)
from torchrl_goalplan.data.ogbench import (
    OGBenchDatasetError,
    convert_dataset,
    export_ogbench_dataset,
    load_ogbench_dataset,
    ogbench_achieved_goal,
    ogbench_experience_replay,
)
from torchrl_goalplan.data.relabel import (
    EpisodeBounds,
    EpisodeGoals,
    ExactMatchSuccess,
    FinalGoals,
    FutureGeometricGoals,
    FutureUniformGoals,
    GoalChunkSampler,
    GoalRelabeler,
    GoalRelabelReplayBuffer,
    GoalStrategy,
    OGBenchTrajectoryGoals,
    ProprioNeighborGoals,
    RandomGoals,
    ThresholdSuccess,
    cross_episode_neighbors,
    first_hit_returns_to_go,
    relabelled_returns_to_go,
)

__all__ = [
    "GoalChunkSampler",
    "first_hit_returns_to_go",
    "relabelled_returns_to_go",
    "MazeGeometry",
    "MazeWaypointPolicy",
    "OGBenchOraclePolicy",
    "EpisodeBounds",
    "EpisodeGoals",
    "ExactMatchSuccess",
    "FinalGoals",
    "FutureGeometricGoals",
    "FutureUniformGoals",
    "OGBenchTrajectoryGoals",
    "GoalRelabeler",
    "GoalRelabelReplayBuffer",
    "GoalStrategy",
    "ProprioNeighborGoals",
    "RandomGoals",
    "ThresholdSuccess",
    "cross_episode_neighbors",
    "DEFAULT_KEY_MAP",
    "POLICY_NAMES",
    "SIDECAR_PATH",
    "CollectionResult",
    "CorrelatedNoisePolicy",
    "LeRobotDatasetError",
    "LeRobotWriter",
    "UniformRandomPolicy",
    "collect_dataset",
    "features_from_tensordict",
    "load_lerobot_dataset",
    "make_policy",
    "make_replay_buffer",
    "normalize_key_map",
    "read_sidecar",
    "MixedDatasetResult",
    "SACConfig",
    "collect_random_episodes",
    "make_mixed_reward_dataset",
    "make_reward_env",
    "make_sac_actor",
    "train_sac",
    "OGBenchDatasetError",
    "convert_dataset",
    "export_ogbench_dataset",
    "load_ogbench_dataset",
    "ogbench_achieved_goal",
    "ogbench_experience_replay",
]

# torchrl.data.datasets.load_dataset("ogbench:NAME", root=DIR) (compat.load_dataset without
# torchrl's registry) reads DIR/NAME.npz
_compat_register("ogbench", "torchrl_goalplan.data.ogbench:ogbench_experience_replay")
