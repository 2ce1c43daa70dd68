"""Waypoints around a trained run's methods: ``torchrl-goalplan eval RUN --waypoints ...``.

Every goal-conditioned method that a recipe evaluates through
:func:`~torchrl_goalplan.recipes.common.evaluate_on_goals` (GCBC, GCSL / WGCSL, GOPlan's
planners, MBOLD's actor, Q-shooting and CEM, the image methods, the crossbreeds) can be
evaluated again with its goal rewritten by a
:class:`~torchrl_goalplan.planners.WaypointPlanner` over a graph of the run's own dataset
(search on the replay buffer, Eysenbach et al. 2019, https://arxiv.org/abs/1906.05253).
:func:`waypoint_evaluation` builds the graph and wraps, for the duration of a ``with`` block,
every policy those evaluations build; the results rows are the recipe's own, with the method
names marked (``"GCBC + waypoints (oracle)"``) and the count of episodes in which the graph
had no path to the goal.

Distances (``WaypointOptions.distance``):

* ``"oracle"``: the maze's true shortest path over its cells
  (:class:`~torchrl_goalplan.planners.MazeOracleDistance`, in cells);
* ``"euclidean"``: the straight line between achieved goals, in goal units;
* ``"run"``: the learned distance of another run (``distance_run``, an MBOLD run's
  ``GCDistanceLoss.distance``, in steps), or the largest of several runs' (an ensemble).

``speed_bound`` holds a learned distance to the dataset's top speed
(:class:`~torchrl_goalplan.planners.SpeedBoundDistance`): ``"prune"`` removes the pairs that
no ``max_edge_length``-step motion of the data could join, ``"floor"`` makes no pair shorter
than its straight line at that speed.

Example:
    >>> opts = WaypointOptions(distance="oracle")
    >>> opts.resolved_reach(), opts.resolved_max_edge()   # one and a half cells, two cells
    (1.5, 2.0)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase

from torchrl_goalplan.data import load_lerobot_dataset
from torchrl_goalplan.data.collection.maze_expert import MazeGeometry
from torchrl_goalplan.data.ogbench import load_ogbench_dataset
from torchrl_goalplan.envs import get_task, make_env
from torchrl_goalplan.planners.waypoints import (
    EnsembleStepDistance,
    EuclideanDistance,
    LearnedStepDistance,
    MazeOracleDistance,
    SpeedBoundDistance,
    WaypointGraph,
    WaypointPlanner,
    check_step_distance,
)
from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.evaluation import _POLICY_WRAPPERS

__all__ = [
    "save_path_picture",
    "WaypointOptions",
    "build_graph",
    "distance_check",
    "results_stem",
    "run_dataset",
    "waypoint_evaluation",
    "waypoint_rows",
]

#: (reach, max_edge_length) by distance, in the distance's units.
_DEFAULTS = {"oracle": (1.5, 2.0), "euclidean": (1.5, 2.0), "run": (10.0, 15.0)}
#: state-side candidate nodes by distance (``None``: all nodes, the exact search).
_CANDIDATES: dict[str, int | None] = {"oracle": None, "euclidean": None, "run": 64}


@dataclass
class WaypointOptions:
    """How the waypoint graph of an evaluation is built and used.

    Attributes:
        distance: ``"oracle"`` (maze tasks), ``"euclidean"`` or ``"run"``.
        distance_run: the run folder whose learned distance weighs the edges (``"run"``), or
            several: their distances are an ensemble whose largest member weighs each edge
            (:class:`~torchrl_goalplan.planners.EnsembleStepDistance`, SoRB's pessimistic
            ensemble of critics).
        nodes: graph nodes, by farthest-point sampling of the dataset's achieved goals.
        reach: the farthest a waypoint may be (default: 1.5 for oracle / euclidean, in cells
            or goal units, 10 steps for a learned distance).
        max_edge_length: longer edges are pruned (default: 2.0, or 15 steps).
        replan_every: steps between replans.
        method: all-pairs shortest paths, ``"dijkstra"`` (SciPy, fast on CPUs for sparse
            graphs) or ``"floyd_warshall"`` (torch, any device).
        candidates: nodes a state is scored against at a replan, its nearest in achieved-goal
            space (the planner's ``candidates``; default: all nodes for oracle / euclidean,
            whose distances are one table lookup or ``cdist``, and 64 for a learned distance,
            whose every pair is a critic row).
        min_distance: the learned distance's floor (``LearnedStepDistance``'s
            ``min_distance``; default 1, the one-step distance of an optimal critic, so that
            no edge has length 0; ``0.0``: the clamp at 0 of earlier versions).
        speed_bound: ``""`` (none), ``"prune"`` or ``"floor"``: the learned distance held to
            the straight line between achieved goals at the dataset's largest one-step
            displacement (:class:`~torchrl_goalplan.planners.SpeedBoundDistance`; the prune's
            horizon is ``max_edge_length``). Only for ``"run"`` (a distance in steps).
    """

    distance: Literal["oracle", "euclidean", "run"] = "oracle"
    distance_run: str | Sequence[str] = ""
    nodes: int = 1000
    reach: float | None = None
    max_edge_length: float | None = None
    replan_every: int = 1
    method: Literal["dijkstra", "floyd_warshall"] = "dijkstra"
    candidates: int | None = None
    min_distance: float | None = None
    speed_bound: Literal["", "prune", "floor"] = ""

    def __post_init__(self) -> None:
        if self.distance not in _DEFAULTS:
            raise ConfigError(f"--waypoints {self.distance!r}: choose from {sorted(_DEFAULTS)}")
        if (self.distance == "run") != bool(self.distance_runs):
            raise ConfigError(
                "--waypoints run needs --graph-distance-run RUN_DIR (and only it takes one)"
            )
        if len(set(self.distance_runs)) != len(self.distance_runs):
            raise ConfigError(f"--graph-distance-run names a run twice: {self.distance_runs}")
        if self.nodes < 2 or self.replan_every < 1:
            raise ConfigError(
                f"need --graph-nodes >= 2 and --replan-every >= 1, got {self.nodes}, "
                f"{self.replan_every}"
            )
        if self.candidates is not None and self.candidates < 1:
            raise ConfigError(f"candidates must be >= 1, got {self.candidates}")
        if self.method not in ("dijkstra", "floyd_warshall"):
            raise ConfigError(f"--graph-method {self.method!r}: dijkstra or floyd_warshall")
        if self.speed_bound not in ("", "prune", "floor"):
            raise ConfigError(f"--graph-speed-bound {self.speed_bound!r}: prune or floor")
        if self.speed_bound and self.distance != "run":
            raise ConfigError(
                "--graph-speed-bound bounds a learned distance in steps (--waypoints run); "
                f"the {self.distance} distance is in goal units already"
            )

    @property
    def distance_runs(self) -> tuple[str, ...]:
        """The distance run folders, as a tuple (empty for oracle / euclidean)."""
        if isinstance(self.distance_run, str):
            return (self.distance_run,) if self.distance_run else ()
        return tuple(str(r) for r in self.distance_run)

    def resolved_reach(self) -> float:
        """``reach``, or its default for the distance."""
        return self.reach if self.reach is not None else _DEFAULTS[self.distance][0]

    def resolved_max_edge(self) -> float:
        """``max_edge_length``, or its default for the distance."""
        if self.max_edge_length is not None:
            return self.max_edge_length
        return _DEFAULTS[self.distance][1]

    def resolved_min_distance(self) -> float:
        """``min_distance``, or its default (1 step) for a learned distance."""
        return 1.0 if self.min_distance is None else self.min_distance

    def resolved_candidates(self) -> int | None:
        """``candidates``, or its default for the distance (``None``: all nodes)."""
        if self.candidates is not None:
            return self.candidates
        return _CANDIDATES[self.distance]

    @property
    def label(self) -> str:
        """The suffix of the method names: ``waypoints (oracle)``, ``waypoints (run x3)``.

        ``waypoints (run, speed prune)`` with :attr:`speed_bound`.
        """
        n = len(self.distance_runs)
        bound = f", speed {self.speed_bound}" if self.speed_bound else ""
        return f"waypoints ({self.distance}{f' x{n}' if n > 1 else ''}{bound})"


def _distance(recipe: Any, options: WaypointOptions, data: TensorDictBase) -> torch.nn.Module:
    """The step distance the options name, for the run's task (``data``: its speed bound)."""
    task = recipe.cfg.task
    spec = get_task(task)
    if options.distance == "oracle":
        env = make_env(task)
        read = MazeGeometry.from_ogbench_env if spec.family == "ogbench" else MazeGeometry.from_env
        try:
            geometry = read(env)
        except (TypeError, ValueError, AttributeError) as err:
            raise ConfigError(f"--waypoints oracle needs a maze task; {task} is not one") from err
        finally:
            env.close()
        return MazeOracleDistance(geometry, goal_indices=spec.achieved_indices)
    if options.distance == "euclidean":
        return EuclideanDistance(goal_indices=spec.achieved_indices)
    floor = options.resolved_min_distance()
    members = [_run_distance(run_dir, task, floor) for run_dir in options.distance_runs]
    learned = members[0] if len(members) == 1 else EnsembleStepDistance(members, reduce="max")
    if not options.speed_bound:
        return learned
    try:
        horizon = options.resolved_max_edge() if options.speed_bound == "prune" else None
        return SpeedBoundDistance.from_data(
            learned, data, goal_indices=spec.achieved_indices or None, horizon=horizon
        )
    except (KeyError, ValueError) as err:
        raise ConfigError(f"--graph-speed-bound: {err}") from err


def _run_distance(run_dir: str, task: str, floor: float) -> LearnedStepDistance:
    """The learned distance of the run at ``run_dir``, checked against ``task``."""
    from torchrl_goalplan.recipes import load_run  # the recipes package imports this module

    other = load_run(run_dir)
    loss = getattr(other, "distance_loss", None)
    if loss is None:
        raise ConfigError(
            f"--graph-distance-run {run_dir}: a {other.name} run has no learned "
            "distance (an MBOLD run has one)"
        )
    if other.cfg.task != task:
        raise ConfigError(
            f"--graph-distance-run {run_dir} was trained on {other.cfg.task}, this run on {task}"
        )
    return LearnedStepDistance(loss.eval(), min_distance=floor)


def build_graph(recipe: Any, options: WaypointOptions, data: TensorDictBase) -> WaypointGraph:
    """The waypoint graph over ``data`` (a run's dataset) with the options' distance.

    Args:
        recipe: the restored run (its ``cfg.task`` names the task).
        options: the graph's options.
        data: flat ``[N]`` transitions with ``observation``, ``achieved_goal``, ``episode``
            and ``step``.

    Returns:
        The graph, its shortest paths computed.

    Raises:
        ConfigError: for an oracle on a task that is not a maze, a distance run without a
            learned distance or of another task, or more nodes than transitions.
    """
    if options.nodes > data.shape[0]:
        raise ConfigError(
            f"--graph-nodes {options.nodes} is more than the dataset's {data.shape[0]} transitions"
        )
    return WaypointGraph.from_dataset(
        data,
        options.nodes,
        _distance(recipe, options, data),
        max_edge_length=options.resolved_max_edge(),
        method=options.method,
    )


def distance_check(graph: WaypointGraph, options: WaypointOptions, data: TensorDictBase) -> dict:
    """The graph's learned distance on the dataset's own near and far pairs, or ``{}``.

    :func:`~torchrl_goalplan.planners.check_step_distance` at the graph's edge cut (a fixed
    draw, seed 0): the share of ``<= 10``-step pairs of the data it joins and of pairs no
    ``max_edge_length``-step motion could join that it joins anyway. Only for ``"run"``
    distances (the oracle and the straight line need no check); it reads the learned distance
    before any speed bound (the prune would make ``far_joined`` 0 by construction).
    """
    if options.distance != "run":
        return {}
    learned = graph.distance
    if isinstance(learned, SpeedBoundDistance):
        learned = learned.distance
    return check_step_distance(
        learned,
        data,
        max_edge_length=options.resolved_max_edge(),
        generator=torch.Generator().manual_seed(0),
    )


@contextlib.contextmanager
def waypoint_evaluation(graph: WaypointGraph, options: WaypointOptions) -> Iterator[list[Any]]:
    """Wrap every policy that :func:`~.evaluation.evaluate_methods` builds in a waypoint planner.

    Args:
        graph: from :func:`build_graph`.
        options: reach and replanning of the planners.

    Yields:
        The list of planners made in the block (one per evaluation), e.g. to read their
        no-path counts.
    """
    made: list[WaypointPlanner] = []

    def wrap(policy: Any) -> WaypointPlanner:
        candidates = options.resolved_candidates()
        planner = WaypointPlanner(
            policy,
            graph,
            reach=options.resolved_reach(),
            replan_every=options.replan_every,
            candidates=candidates,
            candidate_key=None if candidates is None else "achieved_goal",
        )
        made.append(planner)
        return planner

    _POLICY_WRAPPERS.append(wrap)
    try:
        yield made
    finally:
        _POLICY_WRAPPERS.remove(wrap)


def waypoint_rows(
    rows: list[dict[str, Any]],
    options: WaypointOptions,
    planners: list[WaypointPlanner],
    check: dict | None = None,
) -> list[dict[str, Any]]:
    """The recipe's result rows, the method names marked by the options' label.

    Args:
        rows: the recipe's :meth:`~torchrl_goalplan.recipes.Recipe.evaluate` rows.
        options: the graph's options.
        planners: the planners :func:`waypoint_evaluation` made (their no-path counts).
        check: :func:`distance_check`'s report, written under ``waypoints.distance_check``.

    Returns:
        The rows, each with ``waypoints`` (the options; ``candidates`` when the state side is
        preselected; the graph's :meth:`~torchrl_goalplan.planners.WaypointGraph.edge_summary`
        under ``graph``) and ``no_path_steps`` (env steps at
        which the graph had no path to the goal, summed over the evaluation's planners).
    """
    no_path = sum(int(p.no_path_steps) for p in planners)
    info = {"distance": options.distance, "nodes": options.nodes, "reach": options.resolved_reach()}
    if options.resolved_candidates() is not None:
        info["candidates"] = options.resolved_candidates()
    if options.distance == "run":
        info["min_distance"] = options.resolved_min_distance()
        info["distance_runs"] = list(options.distance_runs)  # more than one: max of them
    if planners and isinstance(planners[0].graph.distance, SpeedBoundDistance):
        info["speed_bound"] = options.speed_bound
        info["speed_bound_max_step"] = planners[0].graph.distance.max_step
    if planners:
        info["graph"] = planners[0].graph.edge_summary()
    if check:
        info["distance_check"] = check
    return [
        {**row, "method": f"{row['method']} + {options.label}", "waypoints": info,
         "no_path_steps": no_path}
        for row in rows
    ]  # fmt: skip


def save_path_picture(
    graph: WaypointGraph, goals: TensorDictBase, path: Path, *, num_paths: int = 5
) -> list[list[int]]:
    """Draws the graph's nodes and its shortest paths for the first test goals to ``path``.

    Each path runs from the node nearest to a goal's start (``start_achieved_goal``) to the
    node nearest to its goal, on the first two coordinates of the nodes' achieved goals (a
    maze's x-y): the route the waypoint planner hands its controller, one waypoint at a time.

    Args:
        graph: the waypoint graph.
        goals: test goals with ``start_achieved_goal`` and ``desired_goal``.
        path: the picture (``.png``).

    Keyword Args:
        num_paths: how many goals' paths are drawn.

    Returns:
        The node indices of each drawn path (``[]`` where the graph has none).

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.planners.waypoints import EuclideanDistance
        >>> xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
        >>> g = WaypointGraph(TensorDict(observation=xy, achieved_goal=xy, batch_size=[3]),
        ...                   EuclideanDistance(), max_edge_length=1.5)
        >>> goals = TensorDict(start_achieved_goal=xy[:1], desired_goal=xy[2:], batch_size=[1])
        >>> save_path_picture(g, goals, Path(tempfile.mkdtemp()) / "paths.png")
        [[0, 1, 2]]
    """
    import matplotlib  # local: start-up time, and the Agg backend comes before pyplot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy = graph.node_target[:, :2].cpu()
    n = min(num_paths, goals.shape[0])
    starts = torch.cdist(goals["start_achieved_goal"][:n, :2].float(), xy).argmin(-1)
    ends = torch.cdist(goals["desired_goal"][:n, :2].float(), xy).argmin(-1)
    paths = [graph.path(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.scatter(xy[:, 0], xy[:, 1], s=3, color="0.75", label=f"{xy.shape[0]} nodes")
    for k, nodes in enumerate(paths):
        line = xy[nodes] if nodes else xy[[int(starts[k]), int(ends[k])]]
        ax.plot(line[:, 0], line[:, 1], "-o" if nodes else ":", markersize=3, label=f"goal {k}")
        ax.plot(*goals["start_achieved_goal"][k, :2].tolist(), "ks", markersize=5)
        ax.plot(*goals["desired_goal"][k, :2].tolist(), "r*", markersize=10)
    ax.set_aspect("equal")
    ax.set_title("shortest paths over the dataset graph (square: start, star: goal)", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return paths


def results_stem(options: WaypointOptions) -> str:
    """The results files' stem (never the run's own results).

    ``results_waypoints-oracle``; ``results_waypoints-run-x3`` for an ensemble of three
    distance runs; ``results_waypoints-run-speed-prune`` with the speed bound's prune.
    """
    n = len(options.distance_runs)
    bound = f"-speed-{options.speed_bound}" if options.speed_bound else ""
    return f"results_waypoints-{options.distance}{f'-x{n}' if n > 1 else ''}{bound}"


def run_dataset(recipe: Any) -> TensorDictBase:
    """The run's dataset, read again from where the run found it (nothing is collected).

    Raises:
        ConfigError: if it is not there.
    """
    path = recipe.dataset_path
    if not path.exists():
        raise ConfigError(f"the run's dataset {path} is not there: the graph is built from it")
    if path.suffix == ".npz":
        return load_ogbench_dataset(path, task=recipe.cfg.task)
    return load_lerobot_dataset(path)
