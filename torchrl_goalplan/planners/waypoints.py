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
:class:`VAEStepDistance` (the VAE latent distance, scaled). See ``docs/waypoints.md`` for the
design, the measurements and a script.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_goalplan.planners.common import as_tensor_callable, check_finite
from torchrl_goalplan.planners.compose import LearnedDistanceCost

__all__ = [
    "StepDistance",
    "EuclideanDistance",
    "MazeOracleDistance",
    "LearnedStepDistance",
    "GoalValueStepDistance",
    "VAEStepDistance",
    "pairwise_distances",
    "farthest_point_sampling",
    "nearest_nodes",
    "select_nodes",
    "floyd_warshall",
    "all_pairs_shortest_paths",
    "WaypointGraph",
    "WaypointPlanner",
]

_INF = float("inf")


# ============================================================================ distances
@runtime_checkable
class StepDistance(Protocol):
    """Protocol of step distances: ``distance(source (M, D_s), target (M, G)) -> (M,)``.

    ``source`` holds states (usually observations), ``target`` goals (usually achieved goals, in
    the space of ``desired_goal``); row ``m`` of the output estimates the number of environment
    steps from ``source[m]`` to a state achieving ``target[m]`` (``inf``: unreachable). Rows are
    independent. A distance may also define ``pairwise(source (P, D_s), target (Q, G)) -> (P,
    Q)``, an equivalent fast path for all pairs, which :func:`pairwise_distances` uses.

    Examples:
        >>> isinstance(EuclideanDistance(), StepDistance)
        True
    """

    def __call__(self, source: Tensor, target: Tensor) -> Tensor:  # noqa: D102
        ...


def _select(x: Tensor, indices: Sequence[int] | None) -> Tensor:
    return x if indices is None else x[..., list(indices)]


class EuclideanDistance(nn.Module):
    """``||source[..., goal_indices] - target|| / step_size``: straight-line steps.

    Args:
        goal_indices: entries of the source that the target is about (e.g. ``(0, 1)``, the
            ball's position in a PointMaze observation); ``None``: the whole source.
        step_size: length covered per step (the result counts steps of this length).

    Raises:
        ValueError: for ``step_size <= 0``.

    Examples:
        >>> d = EuclideanDistance(goal_indices=(0, 1), step_size=0.5)
        >>> d(torch.tensor([[0.0, 0.0, 9.0]]), torch.tensor([[3.0, 4.0]]))
        tensor([10.])
    """

    def __init__(self, goal_indices: Sequence[int] | None = None, step_size: float = 1.0) -> None:
        super().__init__()
        if step_size <= 0:
            raise ValueError(f"step_size must be > 0, got {step_size}")
        self.goal_indices = None if goal_indices is None else tuple(int(i) for i in goal_indices)
        self.step_size = float(step_size)

    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D_s), (M, G) -> (M,)``."""
        diff = _select(source, self.goal_indices).float() - target.float()
        return diff.norm(dim=-1) / self.step_size

    def pairwise(self, source: Tensor, target: Tensor) -> Tensor:
        """``(P, D_s), (Q, G) -> (P, Q)``, with :func:`torch.cdist`."""
        src = _select(source, self.goal_indices).float()
        return torch.cdist(src, target.float()) / self.step_size


class MazeOracleDistance(nn.Module):
    """The true shortest-path distance over a maze's free cells (breadth-first search).

    ``steps_per_cell`` times the number of 4-connected cell moves between the cells of the
    source's position and of the target (``inf`` when no path joins them); inside one cell, the
    straight-line distance in cell units times ``steps_per_cell``. The cell table comes from
    :class:`~torchrl_goalplan.data.maze_expert.MazeGeometry` (gymnasium-robotics PointMaze /
    AntMaze, or OGBench's layout), whose distances are a breadth-first search from every cell.
    An oracle: for upper bounds ("how good are waypoints with a perfect distance?") and tests.

    Args:
        geometry: the maze, e.g. ``MazeGeometry.from_env(env)``.

    Keyword Args:
        goal_indices: entries of the source holding its ``(x, y)`` position (PointMaze: 0, 1).
        steps_per_cell: steps counted per cell move.

    Examples:
        >>> from torchrl_goalplan.data.maze_expert import MazeGeometry
        >>> geo = MazeGeometry([[1, 1, 1, 1, 1], [1, 0, 1, 0, 1], [1, 0, 0, 0, 1],
        ...                     [1, 1, 1, 1, 1]])
        >>> d = MazeOracleDistance(geo)
        >>> a, b = geo.centers[0], geo.centers[1]      # the tops of the two arms of the U
        >>> d(a[None], b[None])                         # around the wall: 4 cells
        tensor([4.])
    """

    def __init__(
        self,
        geometry: Any,
        *,
        goal_indices: Sequence[int] = (0, 1),
        steps_per_cell: float = 1.0,
    ) -> None:
        super().__init__()
        if steps_per_cell <= 0:
            raise ValueError(f"steps_per_cell must be > 0, got {steps_per_cell}")
        self.geometry = geometry
        self.goal_indices = tuple(int(i) for i in goal_indices)
        self.steps_per_cell = float(steps_per_cell)
        cells = geometry.distance.T.float()  # distance[t, c]: from c to t; cells[c, t]
        self.register_buffer("cell_distance", torch.where(cells < 0, _INF, cells), persistent=False)

    def _cells(self, xy: Tensor) -> Tensor:
        return self.geometry.cell_index(xy.cpu().float()).to(xy.device)

    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D_s), (M, 2) -> (M,)``."""
        src = _select(source, self.goal_indices).float()
        tgt = target.float()
        cs, ct = self._cells(src), self._cells(tgt)
        table = self.cell_distance.to(src.device)
        within = (src - tgt).norm(dim=-1) / self.geometry.cell_size
        out = torch.where(cs == ct, within, table[cs, ct])
        return out * self.steps_per_cell

    def pairwise(self, source: Tensor, target: Tensor) -> Tensor:
        """``(P, D_s), (Q, 2) -> (P, Q)``, a table lookup."""
        src = _select(source, self.goal_indices).float()
        tgt = target.float()
        cs, ct = self._cells(src), self._cells(tgt)
        table = self.cell_distance.to(src.device)
        within = torch.cdist(src, tgt) / self.geometry.cell_size
        out = torch.where(cs[:, None] == ct[None, :], within, table[cs][:, ct])
        return out * self.steps_per_cell


def _squeeze_rows(out: Tensor, m: int) -> Tensor:
    if out.dim() == 2 and out.shape[-1] == 1:
        out = out.squeeze(-1)
    if out.shape != (m,):
        raise ValueError(
            f"a step distance must return (M,) = ({m},) values, got {tuple(out.shape)}"
        )
    return out


class LearnedStepDistance(LearnedDistanceCost):
    """A loss's learned distance in steps: ``loss.distance(td)`` on ``(source, target)`` pairs.

    For :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (MBOLD: the TD3 + CQL critic's
    ``Q(s, pi(s, g), g)`` turned into steps by its ``qvalue_to_distance``, ``>= 1`` for an
    optimal critic) and :class:`~torchrl_goalplan.objectives.TemporalDistanceLoss` (a regressed
    offset in steps, clipped at its ``maxdist`` during training: edges longer than ``maxdist``
    cannot be told apart, so prune at ``max_edge_length < maxdist``). Negative outputs are
    clamped to 0. Called without gradients. It is the planning cost
    :class:`~torchrl_goalplan.planners.LearnedDistanceCost` read on one state instead of a
    predicted trajectory's last.

    Args:
        loss: any object with ``distance(tensordict) -> (M,)`` (or ``(M, 1)``).

    Keyword Args:
        observation_key: where the source goes in the loss's networks.
        goal_key: where the target goes.

    Raises:
        TypeError: if ``loss`` has no ``distance`` method.

    Examples:
        >>> class Toy:
        ...     def distance(self, td):
        ...         return (td["observation"][:, :2] - td["desired_goal"]).abs().sum(-1)
        >>> LearnedStepDistance(Toy())(torch.zeros(2, 4), torch.ones(2, 2))
        tensor([2., 2.])
    """

    @torch.no_grad()
    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D_s), (M, G) -> (M,)`` steps."""
        return super().forward(source.unsqueeze(1), target).clamp_min(0.0)


class GoalValueStepDistance(nn.Module):
    r"""GOPlan's goal value ``V(s, g)`` inverted into steps.

    :class:`~torchrl_goalplan.objectives.GoalValueLoss` fits ``V`` to
    ``y = r + (1 - r) gamma V(s', g)`` with 0/1 rewards (``r = 1`` on the transition that
    reaches the goal). An optimal ``V`` of a state ``d >= 1`` transitions from the goal is then
    :math:`\gamma^{d-1}`, so

    .. math:: d = 1 + \log V / \log \gamma.

    With ``stop_bootstrap_on_success=False`` (the paper's ``y = r + gamma V'``) a policy that
    stays at the goal collects :math:`\gamma^{d-1} / (1 - \gamma)`, so ``V (1 - gamma)`` is
    inverted instead. Values are clipped to ``[min_value, 1]`` first (values at or below 0,
    "never", map to the longest distance, ``1 + log(min_value) / log(gamma)``).

    Args:
        value: ``value(observation (M, D), goal (M, G)) -> (M,)`` or ``(M, 1)``, e.g. the
            :class:`~torchrl_goalplan.modules.GoalValue` TensorDict module (in-keys
            ``[observation, desired_goal]``) or a ``GoalValueNet``.

    Keyword Args:
        gamma: the value's discount (GOPlan: 0.98).
        stop_bootstrap_on_success: the loss's setting (default ``True``, as GOPlan's code).
        min_value: lower clip of the (rescaled) value.

    Raises:
        ValueError: ``gamma`` outside ``(0, 1)`` or ``min_value`` outside ``(0, 1)``.

    Examples:
        >>> d = GoalValueStepDistance(lambda s, g: torch.full((s.shape[0], 1), 0.5**4),
        ...                           gamma=0.5)
        >>> d(torch.zeros(2, 3), torch.zeros(2, 2))
        tensor([5., 5.])
    """

    def __init__(
        self,
        value: Callable[[Tensor, Tensor], Tensor] | TensorDictModuleBase,
        *,
        gamma: float = 0.98,
        stop_bootstrap_on_success: bool = True,
        min_value: float = 1e-6,
    ) -> None:
        super().__init__()
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {gamma}")
        if not 0.0 < min_value < 1.0:
            raise ValueError(f"min_value must be in (0, 1), got {min_value}")
        self.value = as_tensor_callable(value)
        self.gamma = float(gamma)
        self.stop_bootstrap_on_success = bool(stop_bootstrap_on_success)
        self.min_value = float(min_value)

    @torch.no_grad()
    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D), (M, G) -> (M,)`` steps (``>= 1``)."""
        v = _squeeze_rows(self.value(source, target), source.shape[0]).float()
        if not self.stop_bootstrap_on_success:
            v = v * (1.0 - self.gamma)
        v = v.clamp(self.min_value, 1.0)
        return 1.0 + v.log() / math.log(self.gamma)


class VAEStepDistance(nn.Module):
    """The VAE latent distance ``||mu(source) - mu(target)||`` scaled into steps.

    MBOLD's RIG baseline (:class:`~torchrl_goalplan.modules.VAELatentDistance`). The target is
    encoded like an observation, so build the graph with ``target_key="observation"`` and give
    the planner goal observations (see :class:`WaypointGraph`). The latent distance has no
    unit: ``steps_per_unit`` converts it (calibrate it on dataset pairs a known number of steps
    apart).

    Args:
        vae: a ``StateVAE`` / ``ConvVAE`` (anything with ``encode``) or a
            ``VAELatentDistance``.

    Keyword Args:
        steps_per_unit: steps per unit of latent distance.

    Examples:
        >>> from torchrl_goalplan.modules import StateVAE
        >>> d = VAEStepDistance(StateVAE(4, 2, num_cells=(8,)))
        >>> x = torch.randn(3, 4)
        >>> d(x, x)
        tensor([0., 0., 0.])
    """

    def __init__(self, vae: nn.Module, *, steps_per_unit: float = 1.0) -> None:
        super().__init__()
        from torchrl_goalplan.modules.vae import VAELatentDistance

        if steps_per_unit <= 0:
            raise ValueError(f"steps_per_unit must be > 0, got {steps_per_unit}")
        self.cost = vae if isinstance(vae, VAELatentDistance) else VAELatentDistance(vae)
        self.steps_per_unit = float(steps_per_unit)

    @torch.no_grad()
    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, *obs_shape), (M, *obs_shape) -> (M,)``."""
        return self.cost(source.unsqueeze(1), target) * self.steps_per_unit


def pairwise_distances(
    distance: Callable[[Tensor, Tensor], Tensor],
    source: Tensor,
    target: Tensor,
    *,
    chunk_size: int = 1 << 16,
) -> Tensor:
    """All pairs of a step distance: ``out[p, q] = distance(source[p], target[q])``.

    Uses ``distance.pairwise`` when the distance has one; otherwise calls the distance on
    chunks of at most ``chunk_size`` rows of the flattened pairs (a Python loop over chunks, not
    over rows). NaN outputs become ``inf`` (no edge).

    Args:
        distance: a :class:`StepDistance`.
        source: ``(P, D_s)``.
        target: ``(Q, G)``.

    Keyword Args:
        chunk_size: rows per call of the distance.

    Returns:
        ``(P, Q)`` float32 distances.

    Examples:
        >>> pairwise_distances(lambda s, g: (s - g).abs().sum(-1),
        ...                    torch.tensor([[0.0], [1.0]]), torch.tensor([[0.0], [3.0]]))
        tensor([[0., 3.],
                [1., 2.]])
    """
    p, q = source.shape[0], target.shape[0]
    fast = getattr(distance, "pairwise", None)
    with torch.no_grad():
        if callable(fast):
            out = fast(source, target).float()
        else:
            rows = max(1, chunk_size // max(q, 1))
            parts = []
            for a in range(0, p, rows):
                src = source[a : a + rows]
                n = src.shape[0]
                s = src.repeat_interleave(q, dim=0)
                t = target.repeat(n, *([1] * (target.dim() - 1)))
                parts.append(_squeeze_rows(distance(s, t), n * q).float().reshape(n, q))
            out = torch.cat(parts) if parts else source.new_zeros(0, q)
    if out.shape != (p, q):
        raise ValueError(f"pairwise distances of shape {tuple(out.shape)}, expected ({p}, {q})")
    return torch.nan_to_num(out, nan=_INF)


# ============================================================================ node selection
def farthest_point_sampling(points: Tensor, num: int, *, start: int = 0) -> Tensor:
    """Greedy k-centres: ``num`` indices of points spread over the set (Gonzalez 1985).

    Starting from ``points[start]``, each iteration adds the point farthest (Euclidean) from
    those chosen so far: one vectorised update of the ``(N,)`` distances to the chosen set and
    one ``argmax`` per chosen point, no host synchronisation. The chosen set covers the data
    within twice the optimal k-centre radius.

    Args:
        points: ``(N, ...)`` points (flattened after the first dimension).
        num: how many to choose, ``1 <= num <= N``.

    Keyword Args:
        start: index of the first point.

    Returns:
        ``(num,)`` int64 indices, in the order chosen (any prefix is itself a k-centres set).

    Raises:
        ValueError: for ``num`` outside ``[1, N]``, a bad ``start``, or non-finite points.

    Examples:
        >>> pts = torch.tensor([[0.0], [0.1], [1.0], [0.5]])
        >>> farthest_point_sampling(pts, 3).tolist()
        [0, 2, 3]
    """
    n = points.shape[0] if points.dim() else 0
    if not 1 <= num <= n:
        raise ValueError(f"need 1 <= num <= {n} (the number of points), got num={num}")
    if not 0 <= start < n:
        raise ValueError(f"start must index a point (0 <= start < {n}), got {start}")
    pts = points.reshape(n, -1).float()
    check_finite("points", pts)
    chosen = torch.empty(num, dtype=torch.long, device=pts.device)
    nearest = torch.full((n,), _INF, device=pts.device)
    cur = torch.tensor(start, device=pts.device)
    for i in range(num):
        chosen[i] = cur
        torch.minimum(nearest, (pts - pts[cur]).square().sum(-1), out=nearest)
        cur = nearest.argmax()
    return chosen


def nearest_nodes(points: Tensor, nodes: Tensor, *, chunk_size: int = 1 << 22) -> Tensor:
    """Index of the nearest node (Euclidean) of every point, in chunks of the ``(N, K)`` table.

    Args:
        points: ``(N, ...)``.
        nodes: ``(K, ...)`` of the same trailing shape.

    Keyword Args:
        chunk_size: entries of the distance table computed at once (memory bound).

    Returns:
        ``(N,)`` int64 indices into ``nodes``.

    Examples:
        >>> nearest_nodes(torch.tensor([[0.2], [0.9]]), torch.tensor([[0.0], [1.0]])).tolist()
        [0, 1]
    """
    n, k = points.shape[0], nodes.shape[0]
    pts, nds = points.reshape(n, -1).float(), nodes.reshape(k, -1).float()
    rows = max(1, chunk_size // max(k, 1))
    out = [torch.cdist(pts[a : a + rows], nds).argmin(-1) for a in range(0, n, rows)]
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.long, device=points.device)


def _check_dataset(dataset: Any, keys: Sequence[NestedKey]) -> None:
    if not isinstance(dataset, TensorDictBase):
        raise TypeError(f"the dataset must be a TensorDict, got {type(dataset).__name__}")
    if dataset.batch_dims != 1:
        raise ValueError(
            f"the dataset must be a flat [N] TensorDict of transitions (docs/conventions.md), "
            f"got batch size {tuple(dataset.batch_size)}"
        )
    present = set(dataset.keys(include_nested=True))
    missing = [k for k in keys if k not in present]
    if missing:
        raise KeyError(
            f"the dataset has no {missing}; its keys are {sorted(map(str, present))} "
            "(pass the key names used by your data)"
        )


def select_nodes(
    dataset: TensorDictBase,
    num_nodes: int,
    *,
    key: NestedKey = "achieved_goal",
    keep_keys: Sequence[NestedKey] = ("observation", "achieved_goal"),
    start: int = 0,
) -> TensorDict:
    """Graph nodes: ``num_nodes`` dataset states by farthest-point sampling on ``key``.

    Args:
        dataset: flat ``[N]`` transitions (docs/conventions.md).
        num_nodes: ``K``, at most ``N`` (thousands, as SoRB's replay-buffer graphs).

    Keyword Args:
        key: the space the selection spreads the nodes over (the one the distance reads,
            usually ``"achieved_goal"``).
        keep_keys: the entries kept for each node.
        start: dataset row of the first node.

    Returns:
        A ``[K]`` TensorDict with ``keep_keys`` and ``"index"`` (the dataset rows).

    Raises:
        TypeError: if ``dataset`` is not a TensorDict.
        KeyError: for keys absent from the dataset.
        ValueError: for a dataset that is not flat, ``num_nodes`` outside ``[1, N]`` or
            non-finite entries under ``key``.

    Examples:
        >>> data = TensorDict({"observation": torch.arange(10.0)[:, None].repeat(1, 4),
        ...                    "achieved_goal": torch.arange(10.0)[:, None].repeat(1, 2)}, [10])
        >>> nodes = select_nodes(data, 3)
        >>> nodes["index"].tolist(), nodes["achieved_goal"].shape
        ([0, 9, 4], torch.Size([3, 2]))
    """
    keep_keys = list(keep_keys)
    _check_dataset(dataset, [key, *keep_keys])
    n = dataset.shape[0]
    if not 1 <= num_nodes <= n:
        raise ValueError(
            f"num_nodes={num_nodes} but the dataset has {n} transitions: need 1 <= num_nodes <= {n}"
        )
    points = dataset.get(key)
    if points.is_floating_point() and not bool(torch.isfinite(points).all()):
        raise ValueError(f"the dataset's {key!r} holds NaN or inf values")
    index = farthest_point_sampling(points, num_nodes, start=start)
    out = TensorDict({k: dataset.get(k)[index] for k in keep_keys}, batch_size=[num_nodes])
    out.set("index", index)
    return out


# ============================================================================ shortest paths
def floyd_warshall(weights: Tensor) -> tuple[Tensor, Tensor]:
    """All-pairs shortest paths and next hops of a dense weight matrix (Floyd-Warshall).

    ``K`` vectorised relaxations ``d = min(d, d[:, k:k+1] + d[k:k+1, :])`` of the whole
    ``(K, K)`` matrix, in place, with the successor matrix updated where ``k`` improves a path
    (``nxt[i, j] = nxt[i, k]``). ``O(K^3)`` work in ``K`` large element-wise ops: on a GPU or
    for ``K`` up to a few thousand on a CPU core; see :func:`all_pairs_shortest_paths` for
    large sparse graphs. Why not repeated min-plus squaring: ``log2`` of the diameter times
    ``O(K^3)`` with ``(K, K, K)``-sized (or blocked) temporaries, and no cheaper successor
    update.

    Args:
        weights: ``(K, K)`` edge weights ``w[i, j] >= 0`` of the edge ``i -> j`` (``inf``: no
            edge); the diagonal is taken as 0.

    Returns:
        ``(dist, next_hop)``: ``(K, K)`` float32 path lengths (``inf``: unreachable) and int64
        ``next_hop[i, j]``, the node after ``i`` on a shortest path to ``j`` (``j`` itself for
        an edge, ``i`` on the diagonal, ``-1`` when unreachable).

    Raises:
        ValueError: for a non-square matrix, NaN or negative weights.

    Examples:
        >>> inf = float("inf")
        >>> w = torch.tensor([[0, 1, inf], [inf, 0, 2], [inf, inf, 0]])
        >>> dist, nxt = floyd_warshall(w)
        >>> dist[0, 2].item(), nxt[0, 2].item(), nxt[2, 0].item()
        (3.0, 1, -1)
    """
    k = _check_weights(weights)
    d = weights.detach().float().clone()
    d.fill_diagonal_(0.0)
    cols = torch.arange(k, device=d.device).expand(k, k)
    nxt = torch.where(torch.isfinite(d), cols, torch.full_like(cols, -1))
    via = torch.empty_like(d)
    better = torch.empty(k, k, dtype=torch.bool, device=d.device)
    for m in range(k):
        torch.add(d[:, m : m + 1], d[m : m + 1, :], out=via)
        torch.lt(via, d, out=better)
        torch.minimum(d, via, out=d)
        nxt.copy_(torch.where(better, nxt[:, m : m + 1], nxt))
    return d, nxt


def _check_weights(weights: Tensor) -> int:
    if weights.dim() != 2 or weights.shape[0] != weights.shape[1]:
        raise ValueError(f"weights must be a square (K, K) matrix, got {tuple(weights.shape)}")
    if bool(torch.isnan(weights).any()) or bool((weights < 0).any()):
        raise ValueError("edge weights must be >= 0 and not NaN (use inf for 'no edge')")
    return weights.shape[0]


def _dijkstra(weights: Tensor) -> tuple[Tensor, Tensor]:
    import numpy as np
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import shortest_path

    k = _check_weights(weights)
    w = weights.detach().float().cpu().clone()
    w.fill_diagonal_(_INF)
    rows, cols = torch.isfinite(w).nonzero(as_tuple=True)
    vals = w[rows, cols].double().clamp_min(1e-12).numpy()  # csgraph drops explicit zeros
    # Dijkstra from every node of the *reversed* graph: the predecessor of i on the path from j
    # in the reversed graph is the successor of i towards j in the graph
    graph = csr_matrix((vals, (cols.numpy(), rows.numpy())), shape=(k, k))
    dist_t, pred_t = shortest_path(graph, method="D", directed=True, return_predecessors=True)
    dist = torch.from_numpy(np.ascontiguousarray(dist_t.T)).float()
    nxt = torch.from_numpy(np.ascontiguousarray(pred_t.T)).long()
    nxt = torch.where(nxt < 0, torch.full_like(nxt, -1), nxt)
    nxt.fill_diagonal_(0)
    nxt += torch.diag(torch.arange(k))
    return dist.to(weights.device), nxt.to(weights.device)


def all_pairs_shortest_paths(
    weights: Tensor, method: str = "floyd_warshall"
) -> tuple[Tensor, Tensor]:
    """All-pairs shortest paths with next hops: :func:`floyd_warshall` or SciPy's Dijkstra.

    ``"floyd_warshall"`` runs in torch on the weights' device (``O(K^3)``, vectorised);
    ``"dijkstra"`` runs SciPy's ``csgraph.shortest_path`` on the CPU over the finite edges
    (``O(K E log K)``: much faster for large pruned graphs, e.g. ``k_neighbors`` edges per
    node). Both return the same lengths; with ties, the next hops may differ.

    Args:
        weights: ``(K, K)`` as for :func:`floyd_warshall`.
        method: ``"floyd_warshall"`` or ``"dijkstra"``.

    Returns:
        ``(dist, next_hop)`` as for :func:`floyd_warshall`.

    Raises:
        ValueError: for an unknown method or bad weights.

    Examples:
        >>> w = torch.tensor([[0.0, 1.0, 5.0], [1.0, 0.0, 1.0], [5.0, 1.0, 0.0]])
        >>> all_pairs_shortest_paths(w, "dijkstra")[0][0, 2].item()
        2.0
    """
    if method == "floyd_warshall":
        return floyd_warshall(weights)
    if method == "dijkstra":
        return _dijkstra(weights)
    raise ValueError(f"method must be 'floyd_warshall' or 'dijkstra', got {method!r}")


# ============================================================================ graph
class WaypointGraph(nn.Module):
    """A directed graph over dataset states, weighted by a step distance, with all shortest paths.

    The weight of ``i -> j`` is ``distance(nodes[source_key][i], nodes[target_key][j])``;
    edges longer than ``max_edge_length``, and all but the ``k_neighbors`` shortest out of each
    node, are removed (SoRB's ``MaxDist``: one over-optimistic long edge ruins a path). The
    ``edges`` given (from :meth:`from_dataset`: consecutive states of the dataset's episodes,
    mapped to their nearest nodes) are known to be feasible and are kept whatever their length,
    with their weight from the same distance. The shortest paths and the next-hop matrix are
    computed once, at construction (:func:`all_pairs_shortest_paths`).

    Args:
        nodes: a ``[K]`` TensorDict of node entries (e.g. from :func:`select_nodes`), holding at
            least ``source_key`` and ``target_key``.
        distance: a :class:`StepDistance` (a TensorDict module with in-keys ``[source,
            target]`` is accepted).

    Keyword Args:
        max_edge_length: drop edges longer than this (steps); ``None``: no length cut.
        k_neighbors: keep only the ``k`` shortest outgoing edges of each node; ``None``: all.
        edges: ``(E, 2)`` int64 known-feasible edges ``(i, j)``, kept whatever the pruning.
        source_key: the node entry the distance reads as its source (``"observation"``).
        target_key: the node entry it reads as its target (``"achieved_goal"``; a
            :class:`VAEStepDistance` needs ``"observation"``).
        method: ``"floyd_warshall"`` (torch) or ``"dijkstra"`` (SciPy, CPU).
        chunk_size: rows per distance call while weighing the ``K^2`` pairs.

    Attributes:
        weights: ``(K, K)`` pruned edge weights (``inf``: no edge, 0 on the diagonal).
        dist: ``(K, K)`` shortest-path lengths (``dist_t``: its transpose, contiguous, for
            row gathers of the distances *to* a node).
        next_hop: ``(K, K)`` int64 successors (``-1``: unreachable).

    Raises:
        TypeError: if ``nodes`` is not a TensorDict.
        KeyError: for node entries that are missing.
        ValueError: for bad pruning arguments, edges out of range or non-finite node entries.

    Examples:
        >>> nodes = TensorDict({"observation": torch.tensor([[0.0], [1.0], [2.0]]),
        ...                     "achieved_goal": torch.tensor([[0.0], [1.0], [2.0]])}, [3])
        >>> graph = WaypointGraph(nodes, EuclideanDistance(), max_edge_length=1.5)
        >>> graph.dist[0, 2].item(), graph.path(0, 2)
        (2.0, [0, 1, 2])
    """

    def __init__(
        self,
        nodes: TensorDictBase,
        distance: Callable[[Tensor, Tensor], Tensor] | TensorDictModuleBase,
        *,
        max_edge_length: float | None = None,
        k_neighbors: int | None = None,
        edges: Tensor | None = None,
        source_key: NestedKey = "observation",
        target_key: NestedKey = "achieved_goal",
        method: str = "floyd_warshall",
        chunk_size: int = 1 << 16,
    ) -> None:
        super().__init__()
        _check_dataset(nodes, [source_key, target_key])
        if max_edge_length is not None and not max_edge_length > 0:
            raise ValueError(f"max_edge_length must be > 0 or None, got {max_edge_length}")
        if k_neighbors is not None and k_neighbors < 1:
            raise ValueError(f"k_neighbors must be >= 1 or None, got {k_neighbors}")
        k = nodes.shape[0]
        source, target = nodes.get(source_key), nodes.get(target_key)
        check_finite(f"nodes' {source_key!r}", source)
        check_finite(f"nodes' {target_key!r}", target)
        self.distance = as_tensor_callable(distance)
        self.nodes = nodes
        self.source_key, self.target_key = source_key, target_key
        self.max_edge_length = None if max_edge_length is None else float(max_edge_length)
        self.k_neighbors = k_neighbors
        self.method = method
        self.chunk_size = int(chunk_size)
        full = pairwise_distances(self.distance, source, target, chunk_size=self.chunk_size)
        full = full.clamp_min(0.0)
        keep = torch.ones_like(full, dtype=torch.bool)
        if self.max_edge_length is not None:
            keep &= full <= self.max_edge_length
        if k_neighbors is not None and k_neighbors < k - 1:
            off = full.clone()
            off.fill_diagonal_(_INF)
            idx = off.topk(k_neighbors, dim=1, largest=False).indices
            knn = torch.zeros_like(keep).scatter_(1, idx, True)
            keep &= knn
        if edges is not None:
            edges = torch.as_tensor(edges, dtype=torch.long, device=full.device).reshape(-1, 2)
            if edges.numel() and (int(edges.min()) < 0 or int(edges.max()) >= k):
                raise ValueError(
                    f"edges must index nodes in [0, {k}), got {edges.min()}..{edges.max()}"
                )
            keep[edges[:, 0], edges[:, 1]] = True
        weights = torch.where(keep, full, torch.full_like(full, _INF))
        weights.fill_diagonal_(0.0)
        dist, nxt = all_pairs_shortest_paths(weights, method)
        self.register_buffer("node_source", source.clone(), persistent=False)
        self.register_buffer("node_target", target.clone(), persistent=False)
        self.register_buffer("weights", weights, persistent=False)
        self.register_buffer("dist", dist, persistent=False)
        self.register_buffer("dist_t", dist.T.contiguous(), persistent=False)
        self.register_buffer("next_hop", nxt, persistent=False)
        self.num_episode_edges = 0 if edges is None else int(edges.shape[0])

    @classmethod
    def from_dataset(
        cls,
        dataset: TensorDictBase,
        num_nodes: int,
        distance: Callable[[Tensor, Tensor], Tensor] | TensorDictModuleBase,
        *,
        node_key: NestedKey = "achieved_goal",
        source_key: NestedKey = "observation",
        target_key: NestedKey = "achieved_goal",
        keep_keys: Sequence[NestedKey] | None = None,
        episode_key: NestedKey | None = "episode",
        step_key: NestedKey = "step",
        **kwargs: Any,
    ) -> WaypointGraph:
        """Nodes by farthest-point sampling of a dataset, plus its episodes' transitions as edges.

        Every dataset row is mapped to its nearest node in ``node_key`` space
        (:func:`nearest_nodes`); each pair of consecutive steps of an episode (same
        ``episode_key``, ``step`` and ``step + 1``) whose rows map to two different nodes gives
        the known-feasible edge between them.

        Args:
            dataset: flat ``[N]`` transitions.
            num_nodes: ``K <= N``.
            distance: the :class:`StepDistance`.

        Keyword Args:
            node_key: the space of the farthest-point sampling and of the mapping.
            source_key: see :class:`WaypointGraph`.
            target_key: see :class:`WaypointGraph`.
            keep_keys: node entries kept (default: ``source_key``, ``target_key`` and
                ``"achieved_goal"`` when present).
            episode_key: the episode index (``None``: add no episode edges).
            step_key: the step index inside an episode.
            **kwargs: the other keyword arguments of :class:`WaypointGraph`.

        Returns:
            The graph; ``graph.nodes["index"]`` holds the nodes' dataset rows.

        Raises:
            KeyError: for keys absent from the dataset.
            ValueError: as :func:`select_nodes` and :class:`WaypointGraph`.

        Examples:
            >>> t = torch.arange(20.0)
            >>> data = TensorDict({"observation": t[:, None], "achieved_goal": t[:, None],
            ...                    "episode": torch.zeros(20, dtype=torch.long),
            ...                    "step": torch.arange(20)}, [20])
            >>> g = WaypointGraph.from_dataset(data, 5, EuclideanDistance(), max_edge_length=1.0)
            >>> g.nodes["index"].tolist(), g.num_episode_edges   # nodes 5 apart: no length edge
            ([0, 19, 9, 14, 4], 4)
            >>> g.dist[0, 1].item(), g.dist[1, 0].item()   # the episode went 0 -> 19 only
            (19.0, inf)
        """
        if keep_keys is None:
            keep_keys = [source_key, target_key]
            if "achieved_goal" in dataset.keys(include_nested=True):
                keep_keys.append("achieved_goal")
        keep_keys = list(dict.fromkeys(keep_keys))
        edge_keys = [episode_key, step_key] if episode_key is not None else []
        _check_dataset(dataset, [node_key, *keep_keys, *edge_keys])
        nodes = select_nodes(dataset, num_nodes, key=node_key, keep_keys=keep_keys)
        edges = None
        if episode_key is not None:
            episode = dataset.get(episode_key).reshape(-1).long()
            step = dataset.get(step_key).reshape(-1).long()
            order = torch.argsort(episode * (int(step.max()) + 2) + step)
            episode, step = episode[order], step[order]
            points = dataset.get(node_key)[order]
            node_of = nearest_nodes(points, dataset.get(node_key)[nodes["index"]])
            a, b = node_of[:-1], node_of[1:]
            ok = (episode[:-1] == episode[1:]) & (step[1:] == step[:-1] + 1) & (a != b)
            edges = torch.unique(torch.stack([a[ok], b[ok]], dim=-1), dim=0)
        return cls(
            nodes, distance, edges=edges, source_key=source_key, target_key=target_key, **kwargs
        )

    @property
    def num_nodes(self) -> int:
        """``K``."""
        return self.dist.shape[0]

    def path(self, source: int, target: int) -> list[int]:
        """The node indices of a shortest path, for inspection (a Python walk of ``next_hop``).

        Args:
            source: first node.
            target: last node.

        Returns:
            ``[source, ..., target]``, or ``[]`` when ``target`` is unreachable.
        """
        if int(self.next_hop[source, target]) < 0:
            return []
        out, cur = [int(source)], int(source)
        while cur != target:
            cur = int(self.next_hop[cur, target])
            out.append(cur)
        return out


# ============================================================================ planner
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
