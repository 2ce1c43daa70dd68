"""Goal relabelling: the relabelling replay buffer, goal strategies, success tests, chunks.

* :mod:`~torchrl_goalplan.data.relabel.buffer`: :class:`GoalRelabeler` and
  :class:`GoalRelabelReplayBuffer`.
* :mod:`~torchrl_goalplan.data.relabel.strategies`: the goal strategies (future, final, episode,
  random, proprio neighbours) and :class:`EpisodeBounds`.
* :mod:`~torchrl_goalplan.data.relabel.success`: the success tests of relabelled rewards.
* :mod:`~torchrl_goalplan.data.relabel.chunks`: :class:`GoalChunkSampler`, goal-conditioned
  trajectory chunks, and their returns-to-go.
* :mod:`~torchrl_goalplan.data.relabel.knn`: :func:`cross_episode_neighbors`.

Works on loaded TensorDicts only: imports nothing of :mod:`torchrl_goalplan.data` outside this
package (and of the rest of the package only :mod:`torchrl_goalplan.envs`, for a task's success
threshold, and the helpers :mod:`torchrl_goalplan.compat` and ``torchrl_goalplan._sampling``).

Example:
    >>> from torchrl_goalplan.data.relabel import ThresholdSuccess
    >>> ThresholdSuccess(0.1).goal_key
    'desired_goal'
"""

from torchrl_goalplan.data.relabel.buffer import GoalRelabeler, GoalRelabelReplayBuffer
from torchrl_goalplan.data.relabel.chunks import (
    GoalChunkSampler,
    first_hit_returns_to_go,
    relabelled_returns_to_go,
)
from torchrl_goalplan.data.relabel.knn import cross_episode_neighbors
from torchrl_goalplan.data.relabel.strategies import (
    EpisodeBounds,
    EpisodeGoals,
    FinalGoals,
    FutureGeometricGoals,
    FutureUniformGoals,
    GoalStrategy,
    OGBenchTrajectoryGoals,
    ProprioNeighborGoals,
    RandomGoals,
)
from torchrl_goalplan.data.relabel.success import ExactMatchSuccess, ThresholdSuccess

__all__ = [
    "EpisodeBounds",
    "EpisodeGoals",
    "ExactMatchSuccess",
    "FinalGoals",
    "FutureGeometricGoals",
    "FutureUniformGoals",
    "OGBenchTrajectoryGoals",
    "GoalChunkSampler",
    "GoalRelabelReplayBuffer",
    "GoalRelabeler",
    "GoalStrategy",
    "ProprioNeighborGoals",
    "RandomGoals",
    "ThresholdSuccess",
    "cross_episode_neighbors",
    "first_hit_returns_to_go",
    "relabelled_returns_to_go",
]
