"""The waypoint planner: any goal-conditioned controller, handed waypoints on graph paths.

See :mod:`torchrl_goalplan.planners.waypoints`.
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from torchrl_goalplan.planners.common import check_finite
from torchrl_goalplan.planners.waypoints.distances import _INF, _squeeze_rows
from torchrl_goalplan.planners.waypoints.graph import WaypointGraph, pairwise_distances

__all__ = ["WaypointPlanner"]


class WaypointPlanner(TensorDictModuleBase):
    """Hands a goal-conditioned controller waypoints on shortest graph paths (SoRB).

    At a (re)planning step, for every env ``b`` of the batch (all at once, different goals per
    env), with ``d`` the graph's distance, ``D`` its shortest-path matrix and ``n_i`` its nodes:

    1. the state joins the graph: ``ds[b, i] = d(s_b, n_i)``, pruned at the graph's
       ``max_edge_length``; the goal joins it through its ``goal_neighbors`` nearest nodes:
       ``dg[b, j] = d(n_j, g_b)``;
    2. the path: ``(i*, j*) = argmin ds[b, i] + D[i, j] + dg[b, j]`` (the goal side restricted
       to the ``goal_neighbors`` nodes of smallest ``dg``, which keeps it ``(B, K, m)``);
    3. the waypoint: the farthest node ``p`` on a shortest path from ``i*`` to ``j*``
       (``D[i*, p] + D[p, j*] = D[i*, j*]``) with ``ds[b, i*] + D[i*, p] <= reach`` (``i*``
       when ``i*`` itself is out of reach); when that is ``i*`` and
       the state has arrived there (``ds[b, i*] <= arrival_radius``), the node after it (so
       that a controller standing on a node is not handed that node); the real goal when the
       whole path, or the direct ``d(s_b, g_b)``, is within ``reach``, or when the state has
       arrived at the goal's node ``j*``.

    The controller is then called with ``goal_key`` set to the waypoint (the node's
    ``waypoint_node_key`` entry, its achieved goal by default) and the original goal is put
    back in the output, so envs and success checks see the real goal; the waypoint is written
    under ``waypoint_key`` and a per-env flag under ``no_path_key`` (``(*batch, 1)`` bool).
    A goal the graph cannot reach (and not within reach directly) gets the direct goal, the flag
    and a :func:`warnings.warn` the first time.

    With ``replan_every = k > 1`` each env keeps its waypoint for ``k`` steps; envs whose
    ``is_init_key`` entry is ``True`` (TorchRL's :class:`~torchrl.envs.InitTracker`, which
    :func:`~torchrl_goalplan.envs.make_env` adds) or that were passed to :meth:`reset` replan at
    once. It works in ``env.rollout(policy=planner)`` and collectors; the wrapped controller
    sees the same tensordict (with the waypoint as goal), so its own ``is_init`` handling (e.g.
    :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`'s warm starts) is unchanged.

    Host synchronisations: none inside :meth:`plan` (``(B, K)`` tensor ops only); with
    ``replan_every > 1`` one ``need.any()`` per step (as the CEM planner), and one
    ``no_path.any()`` per replanning step until the first no-path warning has been given.

    Args:
        policy: the controller, a TensorDict module reading ``observation_key`` and
            ``goal_key`` (e.g. a GCSL actor, a CEM or GOPlan planner) and writing its action.
        graph: the :class:`WaypointGraph`.

    Keyword Args:
        reach: the farthest a waypoint may be (steps, in the distance's units); e.g. SoRB's
            ``MaxDist``, or one cell for :class:`MazeOracleDistance`.
        arrival_radius: distance at which the state counts as arrived at the path's first node
            (default ``reach / 4``).
        goal_neighbors: ``m``, nodes through which the goal joins the graph.
        replan_every: steps between replans (``1``: every step).
        observation_key: the state the distance reads as its source.
        goal_key: the goal (read, rewritten for the controller, restored).
        waypoint_node_key: the node entry given as the waypoint (default: the graph's
            ``target_key``).
        waypoint_key: where the waypoint is written.
        no_path_key: where the per-env no-path flag is written.
        is_init_key: the reset flag (absent: ignored; use :meth:`reset`).

    Raises:
        TypeError: for a controller that is not a TensorDict module, or a graph that is not a
            :class:`WaypointGraph`.
        ValueError: for ``reach <= 0``, ``goal_neighbors < 1``, ``replan_every < 1``, or an
            unknown ``waypoint_node_key``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.planners.waypoints import EuclideanDistance, WaypointGraph
        >>> from tensordict.nn import TensorDictModule
        >>> xs = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
        >>> nodes = TensorDict({"observation": xs, "achieved_goal": xs}, [4])
        >>> graph = WaypointGraph(nodes, EuclideanDistance(), max_edge_length=1.5)
        >>> actor = TensorDictModule(lambda s, g: (g - s).clamp(-1, 1),
        ...                          ["observation", "desired_goal"], ["action"])
        >>> planner = WaypointPlanner(actor, graph, reach=1.2)
        >>> td = TensorDict({"observation": torch.zeros(1, 2),
        ...                  "desired_goal": torch.tensor([[3.0, 0.0]])}, [1])
        >>> out = planner(td)
        >>> out["waypoint", "goal"].tolist(), out["desired_goal"].tolist()
        ([[1.0, 0.0]], [[3.0, 0.0]])
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        graph: WaypointGraph,
        *,
        reach: float,
        arrival_radius: float | None = None,
        goal_neighbors: int = 16,
        replan_every: int = 1,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        waypoint_node_key: NestedKey | None = None,
        waypoint_key: NestedKey = ("waypoint", "goal"),
        no_path_key: NestedKey = ("waypoint", "no_path"),
        is_init_key: NestedKey = "is_init",
    ) -> None:
        super().__init__()
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(
                f"the controller must be a TensorDict module (reads {observation_key!r} and "
                f"{goal_key!r}), got {type(policy).__name__}"
            )
        if not isinstance(graph, WaypointGraph):
            raise TypeError(f"graph must be a WaypointGraph, got {type(graph).__name__}")
        if not reach > 0:
            raise ValueError(f"reach must be > 0, got {reach}")
        if goal_neighbors < 1 or replan_every < 1:
            raise ValueError(
                f"need goal_neighbors >= 1 and replan_every >= 1, got {goal_neighbors}, "
                f"{replan_every}"
            )
        node_key = graph.target_key if waypoint_node_key is None else waypoint_node_key
        if node_key not in graph.nodes.keys(include_nested=True):
            raise ValueError(
                f"waypoint_node_key {node_key!r} is not a node entry; the graph keeps "
                f"{sorted(map(str, graph.nodes.keys(include_nested=True)))}"
            )
        self.policy = policy
        self.graph = graph
        self.reach = float(reach)
        self.arrival_radius = self.reach / 4 if arrival_radius is None else float(arrival_radius)
        self.goal_neighbors = min(int(goal_neighbors), graph.num_nodes)
        self.replan_every = int(replan_every)
        self.observation_key, self.goal_key = observation_key, goal_key
        self.waypoint_key, self.no_path_key = waypoint_key, no_path_key
        self.is_init_key = is_init_key
        self.register_buffer("node_waypoint", graph.nodes.get(node_key).clone(), persistent=False)
        in_keys = [observation_key, goal_key, *policy.in_keys, is_init_key]
        self.in_keys = list(dict.fromkeys(in_keys))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, waypoint_key, no_path_key]))
        self.warned_no_path = False
        # env steps at which a goal had no path, summed on the device (read it when done)
        self.register_buffer("no_path_steps", torch.zeros((), dtype=torch.long), persistent=False)
        self.reset()

    # ------------------------------------------------------------------ cache
    def reset(self, mask: Tensor | None = None) -> None:
        """Forgets the kept waypoints, for all envs or where ``mask`` is ``True``.

        Args:
            mask: optional bool tensor of the env batch shape (or flat ``(B,)``).
        """
        if mask is None or self._waypoint is None:
            self._waypoint: Tensor | None = None
            self._no_path: Tensor | None = None
            self._steps: Tensor | None = None
            self._cold: Tensor | None = None
            return
        self._cold = self._cold | mask.reshape(-1).to(self._cold.device)

    # ------------------------------------------------------------------ planning
    def _check_inputs(self, obs: Tensor, goal: Tensor) -> None:
        src, tgt = self.graph.node_source, self.graph.node_target
        if obs.shape[1:] != src.shape[1:]:
            raise ValueError(
                f"{self.observation_key!r} has per-env shape {tuple(obs.shape[1:])} but the "
                f"graph's nodes have {tuple(src.shape[1:])}"
            )
        if goal.shape[1:] != tgt.shape[1:]:
            raise ValueError(
                f"{self.goal_key!r} has per-env shape {tuple(goal.shape[1:])} but the graph's "
                f"node targets ({self.graph.target_key!r}) have {tuple(tgt.shape[1:])}"
            )
        check_finite("state", obs)  # a device-side assertion off the CPU (no host sync)
        check_finite("goal", goal)

    @torch.no_grad()
    def plan(self, observation: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        """Waypoints for a flat batch of envs (no caching, no cadence).

        Args:
            observation: ``(B, *obs_shape)`` states.
            goal: ``(B, *goal_shape)`` goals.

        Returns:
            ``(waypoint (B, *goal_shape), no_path (B,) bool)``.

        Raises:
            ValueError: for shapes that do not match the graph's nodes, or NaN / inf inputs.
        """
        self._check_inputs(observation, goal)
        g = self.graph
        b, m = observation.shape[0], self.goal_neighbors
        dist, nxt = g.dist, g.next_hop
        ds = pairwise_distances(g.distance, observation, g.node_target, chunk_size=g.chunk_size)
        dg = pairwise_distances(g.distance, g.node_source, goal, chunk_size=g.chunk_size).T
        if g.max_edge_length is not None:
            ds = ds.masked_fill(ds > g.max_edge_length, _INF)
            dg = dg.masked_fill(dg > g.max_edge_length, _INF)
        direct = _squeeze_rows(g.distance(observation, goal), b).float()
        dg_top, j_top = dg.topk(m, dim=1, largest=False)  # (B, m)
        via = g.dist_t[j_top].transpose(1, 2) + dg_top[:, None, :]  # (B, K, m): D[i, j_m] + dg
        to_goal, arg = via.min(-1)  # (B, K)
        best, start = (ds + to_goal).min(-1)  # (B,)
        exit_node = j_top.gather(1, arg.gather(1, start[:, None])).squeeze(1)  # (B,)
        cost0 = ds.gather(1, start[:, None]).squeeze(1)
        reachable = torch.isfinite(best)
        start = torch.where(reachable, start, torch.zeros_like(start))
        exit_node = torch.where(reachable, exit_node, torch.zeros_like(exit_node))
        # the path s -> p_0 = start -> ... -> exit -> g: the farthest node p on a shortest path
        # from p_0 to the exit (D[p_0, p] + D[p, exit] = D[p_0, exit]) within reach of s (p_0 when
        # p_0 itself is out of reach): a few (B, K) ops, no walk, no host synchronisation
        d_start = dist[start]  # (B, K): D[p_0, p]
        d_exit = g.dist_t[exit_node]  # (B, K): D[p, exit]
        length = d_start.gather(1, exit_node[:, None])  # (B, 1)
        on_path = d_start + d_exit <= length * (1 + 1e-5) + 1e-4
        within = on_path & (cost0[:, None] + d_start <= self.reach)
        far = torch.where(within, d_start, torch.full_like(d_start, -1.0)).argmax(-1)
        node = torch.where(cost0 <= self.reach, far, start)
        arrived = (node == start) & (cost0 <= self.arrival_radius)
        node = torch.where(arrived, nxt[start, exit_node].clamp_min(0), node)
        use_goal = (~reachable) | (best <= self.reach) | (direct <= self.reach)
        use_goal |= arrived & (start == exit_node)
        wp = torch.where(
            use_goal.reshape(b, *([1] * (goal.dim() - 1))),
            goal,
            self.node_waypoint[node].to(goal.dtype),
        )
        no_path = (~reachable) & ~(direct <= self.reach)
        return wp, no_path

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Calls the controller with the waypoint as its goal; restores the goal.

        Args:
            tensordict: batch ``batch`` (``()`` for one env) holding ``observation_key``,
                ``goal_key``, the controller's in-keys and optionally ``is_init_key``.

        Returns:
            The tensordict with the controller's outputs, the real goal under ``goal_key``,
            ``waypoint_key`` ``(*batch, *goal_shape)`` and ``no_path_key`` ``(*batch, 1)``.

        Raises:
            KeyError: if the observation or the goal is absent.
            ValueError: see :meth:`plan`.
        """
        goal = tensordict.get(self.goal_key, None)
        obs = tensordict.get(self.observation_key, None)
        for key, value in ((self.observation_key, obs), (self.goal_key, goal)):
            if value is None:
                raise KeyError(
                    f"WaypointPlanner reads {key!r}, absent from the tensordict (keys: "
                    f"{sorted(map(str, tensordict.keys(include_nested=True)))})"
                )
        batch = tensordict.batch_size
        b = batch.numel()
        gshape = goal.shape[len(batch) :]
        obs_f, goal_f = obs.reshape(b, *obs.shape[len(batch) :]), goal.reshape(b, *gshape)
        device = goal.device
        if self._waypoint is None or self._waypoint.shape != goal_f.shape:
            self._waypoint = goal_f.clone()
            self._no_path = torch.zeros(b, dtype=torch.bool, device=device)
            self._steps = torch.zeros(b, dtype=torch.long, device=device)
            self._cold = torch.ones(b, dtype=torch.bool, device=device)
        need = self._cold | (self._steps >= self.replan_every)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is not None:
            need = need | is_init.reshape(b, -1).any(-1).to(device)
        if self.replan_every == 1 or bool(need.any()):
            wp, no_path = self.plan(obs_f, goal_f)
            self._waypoint = torch.where(need.reshape(b, *([1] * len(gshape))), wp, self._waypoint)
            self._no_path = torch.where(need, no_path, self._no_path)
            self._steps = torch.where(need, torch.zeros_like(self._steps), self._steps)
            self._cold = torch.zeros_like(self._cold)
            if not self.warned_no_path and bool(no_path.any()):
                self.warned_no_path = True
                warnings.warn(
                    f"WaypointPlanner: {int(no_path.sum())} of {b} goals have no path in the "
                    f"graph and are not within reach ({self.reach}); the controller gets the "
                    f"goal itself (flagged under {self.no_path_key!r}). Warned once.",
                    stacklevel=2,
                )
        self._steps = self._steps + 1
        waypoint = self._waypoint.reshape(*batch, *gshape)
        tensordict.set(self.goal_key, waypoint)
        try:
            out = self.policy(tensordict)
        finally:
            tensordict.set(self.goal_key, goal)
        out = tensordict if out is None else out
        out.set(self.goal_key, goal)
        out.set(self.waypoint_key, waypoint)
        out.set(self.no_path_key, self._no_path.reshape(*batch, 1))
        self.no_path_steps += self._no_path.sum()
        return out
