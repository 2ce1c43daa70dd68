r"""Waypoint planning over a graph of dataset states: search on the replay buffer (SoRB).

Eysenbach, Salakhutdinov, Levine, "Search on the Replay Buffer: Bridging Planning and
Reinforcement Learning", NeurIPS 2019, https://arxiv.org/abs/1906.05253. The planners of the
package look 10-20 steps ahead; on a 1000-step maze they need intermediate goals. This module
builds them from data:

1. **nodes**: :func:`select_nodes` keeps ``K`` dataset states spread over the space the
   distance reads, by farthest-point (k-centres greedy) subsampling
   (:func:`farthest_point_sampling`), with their observations and achieved goals;
2. **edges**: :class:`WaypointGraph` weighs every ordered pair of nodes with a step distance
   (:class:`StepDistance`, ``distance(source (M, D_s), target (M, G)) -> (M,)`` steps), keeps
   the short ones (``max_edge_length`` and / or ``k_neighbors``, as SoRB's ``MaxDist``), and
   adds the transitions of the dataset's episodes, mapped to their nearest nodes, as edges known
   to be feasible;
3. **all-pairs shortest paths** with a successor (next-hop) matrix (:func:`floyd_warshall`, or
   SciPy's Dijkstra for large sparse graphs on the CPU, see :func:`all_pairs_shortest_paths`);
4. **the waypoint policy**: :class:`WaypointPlanner` wraps any goal-conditioned TensorDict
   policy of the package; at each (re)planning step it joins the current state and the goal to
   the graph with the same distance, walks the shortest path and hands the controller the
   achieved goal of the farthest node still within ``reach`` (the real goal once that is within
   reach).

The distance adapters: :class:`EuclideanDistance`, :class:`MazeOracleDistance` (the true
shortest-path distance over a maze's cells, an upper bound), :class:`LearnedStepDistance`
(``GCDistanceLoss.distance``, MBOLD; ``TemporalDistanceLoss.distance``),
:class:`GoalValueStepDistance` (GOPlan's goal value ``V``, inverted into steps) and
:class:`VAEStepDistance` (the VAE latent distance, scaled), and :class:`EnsembleStepDistance`
(several of them, reduced pessimistically as SoRB's ensemble of critics), and
:class:`SpeedBoundDistance` (any of them held to the data's top speed: pairs no motion of
``max_edge_length`` steps could join pruned, or every pair floored by its straight line), with
:func:`check_step_distance` to test a learned distance on the data's own pairs. See
``docs/waypoints.md`` for the design, the measurements and a script.
"""

from torchrl_goalplan.planners.waypoints.distances import (
    EnsembleStepDistance,
    EuclideanDistance,
    GoalValueStepDistance,
    LearnedStepDistance,
    MazeOracleDistance,
    SpeedBoundDistance,
    StepDistance,
    VAEStepDistance,
    check_step_distance,
    max_goal_step,
)
from torchrl_goalplan.planners.waypoints.graph import (
    WaypointGraph,
    all_pairs_shortest_paths,
    farthest_point_sampling,
    floyd_warshall,
    nearest_nodes,
    pairwise_distances,
    select_nodes,
)
from torchrl_goalplan.planners.waypoints.planner import WaypointPlanner

__all__ = [
    "StepDistance",
    "EuclideanDistance",
    "MazeOracleDistance",
    "LearnedStepDistance",
    "GoalValueStepDistance",
    "VAEStepDistance",
    "EnsembleStepDistance",
    "SpeedBoundDistance",
    "max_goal_step",
    "check_step_distance",
    "pairwise_distances",
    "farthest_point_sampling",
    "nearest_nodes",
    "select_nodes",
    "floyd_warshall",
    "all_pairs_shortest_paths",
    "WaypointGraph",
    "WaypointPlanner",
]
