"""Offline data: behaviour policies, LeRobot writer and loader, collection, goal samplers.

Everything public is re-exported here, flat (``from torchrl_goalplan.data import ...``).
"""

from torchrl_goalplan.compat import register_dataset as _compat_register
from torchrl_goalplan.data.collect import CollectionResult, collect_dataset
from torchrl_goalplan.data.goal_chunks import (
    GoalChunkSampler,
    first_hit_returns_to_go,
    relabelled_returns_to_go,
)
from torchrl_goalplan.data.goal_strategies import (
    EpisodeBounds,
    EpisodeGoals,
    FinalGoals,
    FutureGeometricGoals,
    FutureUniformGoals,
    GoalStrategy,
    ProprioNeighborGoals,
    RandomGoals,
)
from torchrl_goalplan.data.goal_success import ExactMatchSuccess, ThresholdSuccess
from torchrl_goalplan.data.goals import GoalRelabeler, GoalRelabelReplayBuffer
from torchrl_goalplan.data.knn import cross_episode_neighbors
from torchrl_goalplan.data.lerobot_io import (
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
from torchrl_goalplan.data.maze_expert import MazeGeometry, MazeWaypointPolicy, OGBenchOraclePolicy
from torchrl_goalplan.data.ogbench_files import (
    OGBenchDatasetError,
    convert_dataset,
    export_ogbench_dataset,
    load_ogbench_dataset,
    ogbench_achieved_goal,
    ogbench_experience_replay,
)
from torchrl_goalplan.data.policies import (
    POLICY_NAMES,
    CorrelatedNoisePolicy,
    UniformRandomPolicy,
    make_policy,
)
from torchrl_goalplan.data.reward_tasks import (
    MixedDatasetResult,
    SACConfig,
    collect_random_episodes,
    make_mixed_reward_dataset,
    make_reward_env,
    make_sac_actor,
    train_sac,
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
_compat_register("ogbench", "torchrl_goalplan.data.ogbench_files:ogbench_experience_replay")
