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


def _reach_table(
    dist: Tensor, reach: float, *, max_fraction: float = 0.5, chunk: int = 256
) -> tuple[Tensor | None, Tensor | None]:
    """For every node the nodes at most ``reach`` from it, in node order (waypoint candidates).

    Returns ``(nodes (K, R) int64, valid (K, R) bool)``, ``R`` the largest such count (rows
    padded with masked entries), or ``(None, None)`` when ``R > max_fraction K`` (the full
    ``(B, K)`` search is then as cheap).
    """
    k = dist.shape[0]
    counts = torch.cat([(dist[a : a + chunk] <= reach).sum(1) for a in range(0, k, chunk)])
    r = int(counts.max()) if k else 0
    if r > max_fraction * k:
        return None, None
    nodes, valid = [], []
    for a in range(0, k, chunk):
        inside = dist[a : a + chunk] <= reach
        # stable sort of "outside" (False first): the nodes within reach first, in node order
        order = torch.argsort((~inside).to(torch.uint8), dim=1, stable=True)[:, :r]
        nodes.append(order)
        valid.append(inside.gather(1, order))
    return torch.cat(nodes), torch.cat(valid)


class _Clock:
    """The planner's host-side step counters."""

    __slots__ = ("t", "next_due", "cold_any", "segment_start")

    def __init__(self) -> None:
        self.t = 0  # env steps taken
        self.next_due = 0  # min over envs of the step of their next replan
        self.cold_any = True  # some env was reset (or nothing planned yet)
        self.segment_start = 0  # the step of the last replan (no-path accounting)


def _any(flag: Tensor) -> bool:
    """``bool(flag.any())``; through NumPy on the CPU (a few microseconds less per step)."""
    if flag.device.type == "cpu":
        return bool(flag.numpy().any())
    return bool(flag.any())


class WaypointPlanner(TensorDictModuleBase):
    """Hands a goal-conditioned controller waypoints on shortest graph paths (SoRB).

    Search on the Replay Buffer (Eysenbach, Salakhutdinov, Levine, NeurIPS 2019). At a
    (re)planning step, for every env ``b`` of the batch (all at once, different goals per env),
    with ``d`` the graph's distance, ``D`` its shortest-path matrix and ``n_i`` its nodes:

    1. the goal joins the graph through its ``goal_neighbors`` nearest nodes,
       ``dg[b, j] = d(n_j, g_b)`` (pruned at the graph's ``max_edge_length``), which gives every
       node's cost to the goal, ``to_goal[b, i] = min_j D[i, j] + dg[b, j]``, and the node ``j``
       by which it leaves the graph. This **goal side depends on the goal only**: it is cached
       per env and computed again only when an env's goal changed, its ``is_init_key`` entry
       is set, or it was passed to :meth:`reset` (one ``(K, R)`` distance call for the ``R``
       refreshed envs; for all ``B`` envs when the distance has a ``pairwise`` fast path, so
       that its rounding does not depend on which envs reset);
    2. the state joins the graph: ``ds[b, i] = d(s_b, n_i)``, pruned at ``max_edge_length``, for
       all ``K`` nodes, or, with ``candidates = c``, only for the ``c`` nodes nearest to the
       state (Euclidean, in the ``candidate_key`` space, e.g. achieved goals): ``B c`` distance
       rows instead of ``B K``, the preselection SoRB-style graphs need when ``d`` is a
       critic. With ``c >= K`` the search is the full one (same nodes, same ties);
    3. the path: ``(i*, j*) = argmin ds[b, i] + to_goal[b, i]``;
    4. the waypoint: the farthest node ``p`` on a shortest path from ``i*`` to ``j*``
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
    once. A goal that changes without a reset is noticed at the env's next replanning step. It
    works in ``env.rollout(policy=planner)`` and collectors; the wrapped controller sees the
    same tensordict (with the waypoint as goal), so its own ``is_init`` handling (e.g.
    :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`'s warm starts) is unchanged.

    Host synchronisations: none inside :meth:`plan`; per step one ``is_init.any()`` (when the
    tensordict has ``is_init_key``; the cadence itself is kept on the host); per replanning step
    one for the envs whose goal side is refreshed, one for the next replanning step (with
    ``replan_every > 1``) and one ``no_path.any()`` until the first no-path warning.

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
        candidates: ``c``, the nodes the state is scored against (its ``c`` nearest in
            ``candidate_key`` space); ``None``: all nodes.
        candidate_key: the entry of the tensordict and of the graph's nodes the preselection
            compares (e.g. ``"achieved_goal"``); ``None``: the observation against the nodes'
            source entry.
        replan_every: steps between replans (``1``: every step).
        observation_key: the state the distance reads as its source.
        goal_key: the goal (read, rewritten for the controller, restored).
        waypoint_node_key: the node entry given as the waypoint (default: the graph's
            ``target_key``).
        waypoint_key: where the waypoint is written.
        no_path_key: where the per-env no-path flag is written.
        is_init_key: the reset flag (absent: ignored; use :meth:`reset`).

    Attributes:
        no_path_steps: ``()`` int64 tensor, the env steps at which a goal had no path, summed
            over the planner's life.

    Raises:
        TypeError: for a controller that is not a TensorDict module, or a graph that is not a
            :class:`WaypointGraph`.
        ValueError: for ``reach <= 0``, ``goal_neighbors < 1``, ``candidates < 1``,
            ``replan_every < 1``, or an unknown ``waypoint_node_key`` / ``candidate_key``.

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
        >>> near = WaypointPlanner(actor, graph, reach=1.2, candidates=2)   # 2 of the 4 nodes
        >>> near.plan(torch.zeros(1, 2), torch.tensor([[3.0, 0.0]]))[0].tolist()
        [[1.0, 0.0]]
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        graph: WaypointGraph,
        *,
        reach: float,
        arrival_radius: float | None = None,
        goal_neighbors: int = 16,
        candidates: int | None = None,
        candidate_key: NestedKey | None = None,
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
        if candidates is not None and candidates < 1:
            raise ValueError(f"candidates must be >= 1 or None, got {candidates}")
        node_keys = set(graph.nodes.keys(include_nested=True))
        node_key = graph.target_key if waypoint_node_key is None else waypoint_node_key
        for what, key in (("waypoint_node_key", node_key), ("candidate_key", candidate_key)):
            if key is not None and key not in node_keys:
                raise ValueError(
                    f"{what} {key!r} is not a node entry; the graph keeps "
                    f"{sorted(map(str, node_keys))}"
                )
        self.policy = policy
        self.graph = graph
        self.reach = float(reach)
        self.arrival_radius = self.reach / 4 if arrival_radius is None else float(arrival_radius)
        self.goal_neighbors = min(int(goal_neighbors), graph.num_nodes)
        self.candidates = None if candidates is None else min(int(candidates), graph.num_nodes)
        self.candidate_key = candidate_key
        self.replan_every = int(replan_every)
        self.observation_key, self.goal_key = observation_key, goal_key
        self.waypoint_key, self.no_path_key = waypoint_key, no_path_key
        self.is_init_key = is_init_key
        self.register_buffer("node_waypoint", graph.nodes.get(node_key).clone(), persistent=False)
        points = graph.node_source if candidate_key is None else graph.nodes.get(candidate_key)
        points = points.reshape(graph.num_nodes, -1).float().clone()
        self.register_buffer("node_candidate", points, persistent=False)
        nodes, valid = _reach_table(graph.dist, self.reach)
        self.register_buffer("reach_nodes", nodes, persistent=False)
        self.register_buffer("reach_valid", valid, persistent=False)
        in_keys = [observation_key, goal_key, *policy.in_keys, is_init_key]
        if candidate_key is not None:
            in_keys.append(candidate_key)
        self.in_keys = list(dict.fromkeys(in_keys))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, waypoint_key, no_path_key]))
        self.warned_no_path = False
        # no-path env steps, summed on the device per segment between replans (see the property)
        self.register_buffer("_no_path_total", torch.zeros((), dtype=torch.long), persistent=False)
        self._no_path_sum: Tensor | None = None
        self._clock = _Clock()  # the host-side cadence (a plain object: no Module.__setattr__)
        self._shape: tuple[torch.Size, torch.Size] | None = None
        self.reset()

    # ------------------------------------------------------------------ cache
    @property
    def no_path_steps(self) -> Tensor:
        """``()`` int64: the env steps at which a goal had no path (read it when done)."""
        if self._no_path_sum is None:
            return self._no_path_total.clone()
        return self._no_path_total + self._no_path_sum * (self._clock.t - self._clock.segment_start)

    def _close_segment(self) -> None:
        if self._no_path_sum is not None:
            self._no_path_total += self._no_path_sum * (self._clock.t - self._clock.segment_start)
        self._clock.segment_start = self._clock.t

    def reset(self, mask: Tensor | None = None) -> None:
        """Forgets the kept waypoints and goal sides, for all envs or where ``mask`` is ``True``.

        Args:
            mask: optional bool tensor of the env batch shape (or flat ``(B,)``).
        """
        if mask is None or self._shape is None:
            self._close_segment()
            self._shape = None
            self._no_path_sum = None
            self._waypoint: Tensor | None = None
            self._no_path: Tensor | None = None
            self._due: Tensor | None = None  # step at which each env replans next
            self._clock.next_due = 0  # min(_due) on the host: no env replans before it
            self._cold: Tensor | None = None
            self._clock.cold_any = True
            self._goal_of: Tensor | None = None  # the goals of the cached goal sides
            self._goal_stale: Tensor | None = None
            self._to_goal: Tensor | None = None
            self._exit: Tensor | None = None
            return
        mask = mask.reshape(-1).to(self._cold.device)
        self._cold = self._cold | mask
        self._goal_stale = self._goal_stale | mask
        self._clock.cold_any = True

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
    def goal_side(self, goal: Tensor) -> tuple[Tensor, Tensor]:
        """Every node's shortest cost to each goal and the node by which the path leaves.

        Args:
            goal: ``(R, *goal_shape)`` goals.

        Returns:
            ``(to_goal (R, K) float32, exit (R, K) int64)``: ``to_goal[r, i] = min_j D[i, j] +
            dg[r, j]`` over the goal's ``goal_neighbors`` nearest nodes ``j`` (``inf``: none
            reaches it) and the minimising ``j``.
        """
        g = self.graph
        dg = pairwise_distances(g.distance, g.node_source, goal, chunk_size=g.chunk_size).T
        if g.max_edge_length is not None:
            dg = dg.masked_fill(dg > g.max_edge_length, _INF)
        dg_top, j_top = dg.topk(self.goal_neighbors, dim=1, largest=False)  # (R, m)
        via = g.dist_t[j_top].transpose(1, 2) + dg_top[:, None, :]  # (R, K, m): D[i, j_m] + dg
        to_goal, arg = via.min(-1)  # (R, K)
        return to_goal, j_top.gather(1, arg)

    def _state_side(self, obs: Tensor, point: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """``ds (B, c)`` and the candidate nodes ``(B, c)`` (``None``: all ``K`` nodes)."""
        g = self.graph
        b = obs.shape[0]
        if self.candidates is None:
            fast = getattr(g.distance, "pairwise", None)
            if callable(fast) and g.max_edge_length is not None:
                # NaN (no edge) and pruning in one (B, K) op: pairwise_distances' values
                ds = fast(obs, g.node_target).float()
                return torch.where(ds <= g.max_edge_length, ds, _INF), None
            ds = pairwise_distances(g.distance, obs, g.node_target, chunk_size=g.chunk_size)
            near = None
        else:
            c = self.candidates
            pts = obs if point is None else point
            pts = pts.reshape(b, -1).float()
            near = torch.cdist(pts, self.node_candidate).topk(c, dim=1, largest=False).indices
            near = near.sort(dim=1).values  # node order: with c = K, the full search's ties
            src = obs.repeat_interleave(c, dim=0)
            out = g.distance(src, g.node_target[near.reshape(-1)])
            ds = torch.nan_to_num(_squeeze_rows(out, b * c).float(), nan=_INF, posinf=_INF)
            ds = ds.reshape(b, c)
        if g.max_edge_length is not None:
            ds = ds.masked_fill(ds > g.max_edge_length, _INF)
        return ds, near

    @torch.no_grad()
    def plan(
        self,
        observation: Tensor,
        goal: Tensor,
        *,
        point: Tensor | None = None,
        goal_side: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Waypoints for a flat batch of envs (no cadence; the goal side as given or computed).

        Args:
            observation: ``(B, *obs_shape)`` states.
            goal: ``(B, *goal_shape)`` goals.

        Keyword Args:
            point: ``(B, ...)`` the states' ``candidate_key`` entry, for the candidate
                preselection (needed when the planner has a ``candidate_key``).
            goal_side: ``(to_goal, exit)`` of :meth:`goal_side` for these goals (``None``:
                computed here).

        Returns:
            ``(waypoint (B, *goal_shape), no_path (B,) bool)``.

        Raises:
            ValueError: for shapes that do not match the graph's nodes, NaN / inf inputs, or a
                missing ``point``.
        """
        self._check_inputs(observation, goal)
        return self._plan(observation, goal, point, goal_side)

    def _plan(
        self,
        observation: Tensor,
        goal: Tensor,
        point: Tensor | None,
        goal_side: tuple[Tensor, Tensor] | None,
    ) -> tuple[Tensor, Tensor]:
        if self.candidates is not None and self.candidate_key is not None and point is None:
            raise ValueError(
                f"the candidate preselection compares {self.candidate_key!r}: pass point="
            )
        g = self.graph
        b = observation.shape[0]
        dist, nxt = g.dist, g.next_hop
        to_goal, exit_of = self.goal_side(goal) if goal_side is None else goal_side
        ds, near = self._state_side(observation, point)
        direct = _squeeze_rows(g.distance(observation, goal), b).float()
        if near is not None:
            to_goal = to_goal.gather(1, near)
        best, arg = (ds + to_goal).min(-1)  # (B,)
        start = arg if near is None else near.gather(1, arg[:, None]).squeeze(1)
        exit_node = exit_of.gather(1, start[:, None]).squeeze(1)  # (B,)
        cost0 = ds.gather(1, arg[:, None]).squeeze(1)
        reachable = torch.isfinite(best)
        start = torch.where(reachable, start, torch.zeros_like(start))
        exit_node = torch.where(reachable, exit_node, torch.zeros_like(exit_node))
        # the path s -> p_0 = start -> ... -> exit -> g: the farthest node p on a shortest path
        # from p_0 to the exit (D[p_0, p] + D[p, exit] = D[p_0, exit]) within reach of s (p_0 when
        # p_0 itself is out of reach): a few (B, K) ops, no walk, no host synchronisation
        if self.reach_nodes is None:
            d_start = dist[start]  # (B, K): D[p_0, p]
            d_exit = g.dist_t[exit_node]  # (B, K): D[p, exit]
            length = d_start.gather(1, exit_node[:, None])  # (B, 1)
            on_path = d_start + d_exit <= length * (1 + 1e-5) + 1e-4
            within = on_path & (cost0[:, None] + d_start <= self.reach)
            far = torch.where(within, d_start, -1.0).argmax(-1)
        else:  # only the nodes within reach of p_0 (in node order: the same ties)
            k = dist.shape[0]
            cand = self.reach_nodes[start]  # (B, R)
            # flat gathers (torch.take) of the (K, K) matrix: far cheaper than 2-D indexing
            d_start = dist.take(start[:, None] * k + cand)  # (B, R): D[p_0, p]
            d_exit = dist.take(cand * k + exit_node[:, None])  # (B, R): D[p, exit]
            length = dist.take(start * k + exit_node)[:, None]  # (B, 1)
            on_path = d_start + d_exit <= length * (1 + 1e-5) + 1e-4
            within = self.reach_valid[start] & on_path & (cost0[:, None] + d_start <= self.reach)
            pick = torch.where(within, d_start, -1.0).argmax(-1, keepdim=True)
            far = cand.gather(1, pick).squeeze(1)
        node = torch.where(cost0 <= self.reach, far, start)
        arrived = (node == start) & (cost0 <= self.arrival_radius)
        hop = nxt.take(start * nxt.shape[1] + exit_node)  # next_hop[p_0, exit]
        node = torch.where(arrived, hop.clamp_min(0), node)
        use_goal = (~reachable) | (best <= self.reach) | (direct <= self.reach)
        use_goal |= arrived & (start == exit_node)
        wp = torch.where(
            use_goal.reshape(b, *([1] * (goal.dim() - 1))),
            goal,
            self.node_waypoint[node].to(goal.dtype),
        )
        no_path = (~reachable) & ~(direct <= self.reach)
        return wp, no_path

    def _refresh_goal_side(self, goal: Tensor, need: Tensor, is_init: Tensor | None) -> None:
        """Recomputes the cached goal side of the replanning envs whose goal is new."""
        stale = self._goal_stale | (goal != self._goal_of).reshape(goal.shape[0], -1).any(-1)
        if is_init is not None:
            stale = stale | is_init
        rows = (need & stale).nonzero().squeeze(1)  # the one host sync of the refresh
        if rows.numel() and callable(getattr(self.graph.distance, "pairwise", None)):
            # a cheap (cdist / table) distance: all rows, so that every goal side is computed
            # with the same shapes (cdist's rounding depends on them) whichever envs reset
            rows = torch.arange(goal.shape[0], device=goal.device)
        if rows.numel():
            to_goal, exit_of = self.goal_side(goal[rows])
            self._to_goal.index_copy_(0, rows, to_goal)
            self._exit.index_copy_(0, rows, exit_of)
            self._goal_of.index_copy_(0, rows, goal[rows])
            self._goal_stale.index_fill_(0, rows, False)

    def _init_batch(self, b: int, goal: Tensor, shape: tuple[torch.Size, torch.Size]) -> None:
        self.reset()
        device, k = goal.device, self.graph.num_nodes
        self._shape = shape
        self._waypoint = goal.clone()
        self._no_path = torch.zeros(b, dtype=torch.bool, device=device)
        self._no_path_sum = torch.zeros((), dtype=torch.long, device=device)
        self._due = torch.zeros(b, dtype=torch.long, device=device)
        self._cold = torch.ones(b, dtype=torch.bool, device=device)
        self._goal_of = goal.clone()
        self._goal_stale = torch.ones(b, dtype=torch.bool, device=device)
        self._to_goal = torch.full((b, k), _INF, device=device)
        self._exit = torch.zeros(b, k, dtype=torch.long, device=device)

    def _replan(
        self, tensordict: TensorDictBase, obs: Tensor, goal: Tensor, is_init: Tensor | None
    ) -> None:
        batch, (_, gshape) = tensordict.batch_size, self._shape
        b = batch.numel()
        obs_f = obs.reshape(b, *obs.shape[len(batch) :])
        goal_f = goal.reshape(b, *gshape)
        point = None
        if self.candidates is not None and self.candidate_key is not None:
            point = tensordict.get(self.candidate_key, None)
            if point is None:
                raise KeyError(
                    f"WaypointPlanner's candidate preselection reads {self.candidate_key!r}, "
                    "absent from the tensordict"
                )
            point = point.reshape(b, -1)
        need = self._cold | (self._due <= self._clock.t)
        if is_init is not None:
            need = need | is_init
        self._check_inputs(obs_f, goal_f)
        self._refresh_goal_side(goal_f, need, is_init)
        wp, no_path = self._plan(obs_f, goal_f, point, (self._to_goal, self._exit))
        self._waypoint = torch.where(need.reshape(b, *([1] * len(gshape))), wp, self._waypoint)
        self._no_path = torch.where(need, no_path, self._no_path)
        self._cold = torch.zeros_like(self._cold)
        self._clock.cold_any = False
        self._close_segment()
        self._no_path_sum = self._no_path.sum()
        if self.replan_every == 1:
            self._clock.next_due = self._clock.t + 1
        else:
            self._due = torch.where(need, self._clock.t + self.replan_every, self._due)
            self._clock.next_due = int(self._due.min())
        self._wp_out = self._waypoint.reshape(*batch, *gshape)
        self._no_path_out = self._no_path.reshape(*batch, 1)
        if not self.warned_no_path and bool(no_path.any()):
            self.warned_no_path = True
            warnings.warn(
                f"WaypointPlanner: {int(no_path.sum())} of {b} goals have no path in the "
                f"graph and are not within reach ({self.reach}); the controller gets the "
                f"goal itself (flagged under {self.no_path_key!r}). Warned once.",
                stacklevel=3,
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Calls the controller with the waypoint as its goal; restores the goal.

        Args:
            tensordict: batch ``batch`` (``()`` for one env) holding ``observation_key``,
                ``goal_key``, the controller's in-keys and optionally ``is_init_key``.

        Returns:
            The tensordict with the controller's outputs, the real goal under ``goal_key``,
            ``waypoint_key`` ``(*batch, *goal_shape)`` and ``no_path_key`` ``(*batch, 1)``.

        Raises:
            KeyError: if the observation, the goal or the ``candidate_key`` entry is absent.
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
        shape = (batch, goal.shape[len(batch) :])
        if shape != self._shape:
            b = batch.numel()
            self._init_batch(b, goal.reshape(b, *shape[1]), shape)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is not None and not _any(is_init):  # the step's one host sync
            is_init = None
        if self._clock.cold_any or self._clock.t >= self._clock.next_due or is_init is not None:
            if is_init is not None:
                is_init = is_init.reshape(batch.numel(), -1).any(-1).to(goal.device)
            self._replan(tensordict, obs, goal, is_init)
        self._clock.t += 1
        tensordict.set(self.goal_key, self._wp_out)
        try:
            out = self.policy(tensordict)
        finally:
            tensordict.set(self.goal_key, goal)
        if out is None:
            out = tensordict
        elif out is not tensordict:
            out.set(self.goal_key, goal)
        out.set(self.waypoint_key, self._wp_out)
        out.set(self.no_path_key, self._no_path_out)
        return out
