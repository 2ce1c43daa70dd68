"""Step distances for waypoint graphs: the protocol and its adapters (SoRB's edge weights).

See :mod:`torchrl_goalplan.planners.waypoints`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from torchrl_goalplan.planners.common import as_tensor_callable
from torchrl_goalplan.planners.compose import LearnedDistanceCost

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
    :class:`~torchrl_goalplan.data.MazeGeometry` (gymnasium-robotics PointMaze /
    AntMaze, or OGBench's layout), whose distances are a breadth-first search from every cell.
    An oracle: for upper bounds ("how good are waypoints with a perfect distance?") and tests.

    Args:
        geometry: the maze, e.g. ``MazeGeometry.from_env(env)``.

    Keyword Args:
        goal_indices: entries of the source holding its ``(x, y)`` position (PointMaze: 0, 1).
        steps_per_cell: steps counted per cell move.

    Examples:
        >>> from torchrl_goalplan.data.collection.maze_expert import MazeGeometry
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
    cannot be told apart, so prune at ``max_edge_length < maxdist``). Outputs are clamped to
    at least ``min_distance`` (0 by default). A critic that over-estimates near pairs (a
    Q-value above the one-step value maps to a distance below 1, and 0 after the clamp) gives
    zero-length edges, and a graph of them puts every goal within ``reach``; SoRB's distances
    count at least one step per edge, so ``min_distance=1`` (the one-step distance of an
    optimal critic) restores that. Called without gradients. It is the planning cost
    :class:`~torchrl_goalplan.planners.LearnedDistanceCost` read on one state instead of a
    predicted trajectory's last.

    Args:
        loss: any object with ``distance(tensordict) -> (M,)`` (or ``(M, 1)``).

    Keyword Args:
        observation_key: where the source goes in the loss's networks.
        goal_key: where the target goes.
        min_distance: the smallest distance returned (``>= 0``).

    Raises:
        TypeError: if ``loss`` has no ``distance`` method.
        ValueError: for ``min_distance < 0``.

    Examples:
        >>> class Toy:
        ...     def distance(self, td):
        ...         return (td["observation"][:, :2] - td["desired_goal"]).abs().sum(-1)
        >>> LearnedStepDistance(Toy())(torch.zeros(2, 4), torch.ones(2, 2))
        tensor([2., 2.])
        >>> LearnedStepDistance(Toy(), min_distance=1.0)(torch.zeros(1, 4), torch.zeros(1, 2))
        tensor([1.])
    """

    def __init__(
        self,
        loss: Any,
        *,
        observation_key: Any = "observation",
        goal_key: Any = "desired_goal",
        min_distance: float = 0.0,
    ) -> None:
        super().__init__(loss, observation_key=observation_key, goal_key=goal_key)
        if not min_distance >= 0:
            raise ValueError(f"min_distance must be >= 0, got {min_distance}")
        self.min_distance = float(min_distance)

    @torch.no_grad()
    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D_s), (M, G) -> (M,)`` steps."""
        return super().forward(source.unsqueeze(1), target).clamp_min(self.min_distance)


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


class EnsembleStepDistance(nn.Module):
    """An ensemble of step distances, reduced pessimistically (SoRB's ensemble of critics).

    SoRB (Eysenbach et al., 2019, Sec. 3.3) trains several critics and weighs each edge by the
    **largest** of their distances: one critic that thinks two far states are near (an edge
    through a wall) is outvoted by the others, and a path is short only if every member agrees.
    ``reduce="mean"`` averages instead. Infinite members stay infinite under both. ``pairwise``
    is the members' fast paths, reduced the same way, when every member has one (the graph then
    uses it); otherwise the graph falls back to the row call.

    Args:
        distances: two or more :class:`StepDistance` members on the same source and target
            spaces (e.g. :class:`LearnedStepDistance` of critics trained with different
            seeds).

    Keyword Args:
        reduce: ``"max"`` (pessimistic, SoRB) or ``"mean"``.

    Raises:
        ValueError: for fewer than two members or an unknown ``reduce``; when called, if the
            members' outputs differ in shape.

    Examples:
        >>> near = EuclideanDistance(step_size=1.0)
        >>> far = EuclideanDistance(step_size=0.5)     # twice the steps for the same line
        >>> d = EnsembleStepDistance([near, far])
        >>> d(torch.zeros(1, 2), torch.tensor([[3.0, 4.0]]))
        tensor([10.])
        >>> d.pairwise(torch.zeros(1, 2), torch.tensor([[3.0, 4.0], [0.0, 1.0]]))
        tensor([[10.,  2.]])
    """

    def __init__(self, distances: Sequence[StepDistance], *, reduce: str = "max") -> None:
        super().__init__()
        members = list(distances)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two distances, got {len(members)}")
        if reduce not in ("max", "mean"):
            raise ValueError(f"reduce must be 'max' or 'mean', got {reduce!r}")
        if all(isinstance(m, nn.Module) for m in members):
            self.members: Sequence[StepDistance] = nn.ModuleList(members)  # moved by .to()
        else:
            self.members = tuple(members)
        self.reduce = reduce
        if all(callable(getattr(m, "pairwise", None)) for m in members):
            self.pairwise = self._pairwise

    def _combine(self, outs: list[Tensor]) -> Tensor:
        shapes = {tuple(o.shape) for o in outs}
        if len(shapes) != 1:
            raise ValueError(f"the ensemble's members returned different shapes: {sorted(shapes)}")
        stacked = torch.stack([o.float() for o in outs])
        return stacked.amax(0) if self.reduce == "max" else stacked.mean(0)

    @torch.no_grad()
    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D_s), (M, G) -> (M,)``: the members' distances, reduced."""
        m = source.shape[0]
        return self._combine([_squeeze_rows(d(source, target), m) for d in self.members])

    @torch.no_grad()
    def _pairwise(self, source: Tensor, target: Tensor) -> Tensor:
        """``(P, D_s), (Q, G) -> (P, Q)``: the members' ``pairwise``, reduced."""
        return self._combine([d.pairwise(source, target) for d in self.members])


def max_goal_step(data: TensorDictBase) -> float:
    """The largest achieved-goal displacement of one transition in ``data``.

    Reads ``("next", "achieved_goal") - "achieved_goal"`` where the data has the next key, and
    otherwise consecutive rows of the same ``"episode"`` (``[N]`` transitions in episode
    order). Only rows with finite goals count.

    Args:
        data: flat ``[N]`` transitions with ``"achieved_goal"`` and either ``("next",
            "achieved_goal")`` or ``"episode"``.

    Returns:
        The largest per-step displacement (the Euclidean norm), in goal units.

    Raises:
        KeyError: without ``"achieved_goal"`` or without both ``("next", "achieved_goal")``
            and ``"episode"``.
        ValueError: if no transition moves (every displacement is 0 or none is finite).

    Examples:
        >>> from tensordict import TensorDict
        >>> ag = torch.tensor([[0.0, 0.0], [0.3, 0.4], [0.3, 0.5], [9.0, 9.0]])
        >>> max_goal_step(TensorDict(achieved_goal=ag, episode=torch.tensor([0, 0, 0, 1]),
        ...                          batch_size=[4]))
        0.5
    """
    if "achieved_goal" not in data.keys():
        raise KeyError("max_goal_step needs 'achieved_goal' in the data")
    goal = data["achieved_goal"].float()
    if ("next", "achieved_goal") in data.keys(include_nested=True):
        step = (data["next", "achieved_goal"].float() - goal).norm(dim=-1)
    elif "episode" in data.keys():
        same = data["episode"][1:] == data["episode"][:-1]
        step = (goal[1:] - goal[:-1]).norm(dim=-1)[same]
    else:
        raise KeyError("max_goal_step needs ('next', 'achieved_goal') or 'episode' in the data")
    step = step[torch.isfinite(step)]
    largest = float(step.max()) if step.numel() else 0.0
    if not largest > 0:
        raise ValueError("no transition of the data moves its achieved goal: no speed to bound")
    return largest


class SpeedBoundDistance(nn.Module):
    """A step distance held to what the data's top speed allows: a floor, or a prune.

    A state cannot achieve a goal in fewer steps than the straight line between them takes at
    the largest displacement one transition of the dataset makes (``max_step``,
    :func:`max_goal_step`). That lower bound holds for every pair whatever a learned distance
    says, and it repairs one failure of learned critics in a graph: two states far apart
    (across a wall, or at two ends of a maze) that the critic scores as a few steps apart give
    an edge the controller cannot follow. Two ways to apply it:

    * ``horizon=None`` (the floor): ``max(distance(s, g), ||s[goal_indices] - g|| / max_step)``;
      every pair's length changes where the line is the larger, the near ones too;
    * ``horizon=H`` (the prune): pairs whose line takes more than ``H`` steps at top speed are
      unreachable (``inf``), every other pair keeps the inner distance unchanged. With ``H`` the
      graph's ``max_edge_length`` this removes exactly the edges (and the joins of states and
      goals) that no ``H``-step motion of the data could make, and leaves a sound critic's graph
      as it was.

    The bound is only as right as the data's speed: a dataset of slow motions under-estimates
    ``max_step`` and removes feasible pairs. Where the inner distance has ``pairwise``, so does
    this (with :func:`torch.cdist`).

    Args:
        distance: any :class:`StepDistance`.
        max_step: the largest achieved-goal displacement of one step (``> 0``).

    Keyword Args:
        goal_indices: entries of the source that the target is about; ``None``: the whole
            source.
        horizon: ``None`` for the floor; the prune's horizon in steps (``> 0``) otherwise.

    Raises:
        ValueError: for ``max_step`` or ``horizon`` not finite and ``> 0``.

    Examples:
        >>> class Optimist(nn.Module):                  # every pair "one step" apart
        ...     def forward(self, s, g):
        ...         return torch.ones(s.shape[0])
        >>> s, g = torch.zeros(2, 2), torch.tensor([[0.2, 0.0], [3.0, 4.0]])
        >>> SpeedBoundDistance(Optimist(), max_step=0.5)(s, g)      # 5 units: 10 steps at least
        tensor([ 1., 10.])
        >>> SpeedBoundDistance(Optimist(), max_step=0.5, horizon=4.0)(s, g)
        tensor([1., inf])
    """

    def __init__(
        self,
        distance: StepDistance,
        max_step: float,
        *,
        goal_indices: Sequence[int] | None = None,
        horizon: float | None = None,
    ) -> None:
        super().__init__()
        for name, value in (("max_step", max_step), ("horizon", horizon)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        self.distance = distance
        self.max_step = float(max_step)
        self.horizon = None if horizon is None else float(horizon)
        self.goal_indices = None if goal_indices is None else tuple(int(i) for i in goal_indices)
        if callable(getattr(distance, "pairwise", None)):
            self.pairwise = self._pairwise

    @classmethod
    def from_data(
        cls,
        distance: StepDistance,
        data: TensorDictBase,
        *,
        goal_indices: Sequence[int] | None = None,
        horizon: float | None = None,
    ) -> SpeedBoundDistance:
        """The bound at ``data``'s top speed (:func:`max_goal_step`).

        Raises:
            KeyError, ValueError: as :func:`max_goal_step` and the constructor.
        """
        return cls(distance, max_goal_step(data), goal_indices=goal_indices, horizon=horizon)

    def _bound(self, inner: Tensor, line: Tensor) -> Tensor:
        steps = line / self.max_step
        if self.horizon is None:
            return torch.maximum(inner, steps)
        return inner.masked_fill(steps > self.horizon, _INF)

    @torch.no_grad()
    def forward(self, source: Tensor, target: Tensor) -> Tensor:
        """``(M, D_s), (M, G) -> (M,)`` steps."""
        inner = _squeeze_rows(self.distance(source, target), source.shape[0]).float()
        line = (_select(source, self.goal_indices).float() - target.float()).norm(dim=-1)
        return self._bound(inner, line)

    @torch.no_grad()
    def _pairwise(self, source: Tensor, target: Tensor) -> Tensor:
        """``(P, D_s), (Q, G) -> (P, Q)``."""
        inner = self.distance.pairwise(source, target).float()
        line = torch.cdist(_select(source, self.goal_indices).float(), target.float())
        return self._bound(inner, line)


def check_step_distance(
    distance: StepDistance,
    data: TensorDictBase,
    *,
    max_edge_length: float,
    near_steps: int = 10,
    pairs: int = 20_000,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """How a step distance treats pairs of the dataset whose answer the data itself give.

    Two kinds of pairs, both read from ``data`` alone (no map, no evaluation goal):

    * **near**: a state and the achieved goal ``k <= near_steps`` transitions later in its own
      episode: an ``k``-step motion joins them, so an edge of ``max_edge_length`` should
      (``near_joined``, the share scored ``<= max_edge_length``; higher is better);
    * **far**: random pairs whose straight line takes more than ``max_edge_length`` steps at
      the data's top speed (:func:`max_goal_step`): no such motion joins them
      (``far_joined``, the share scored ``<= max_edge_length``; lower is better).

    A learned critic that joins states through walls or across the maze shows as a high
    ``far_joined``; one that cannot tell near states apart as a low ``near_joined``. Use it to
    reject a critic before building a graph on it (e.g. train another seed), as the waypoint
    results in ``docs/waypoints.md`` do.

    Args:
        distance: any :class:`StepDistance` (observations to achieved goals).
        data: flat ``[N]`` transitions in episode order with ``"observation"``,
            ``"achieved_goal"`` and ``"episode"``.

    Keyword Args:
        max_edge_length: the graph's edge cut, in the distance's steps.
        near_steps: the largest offset of the near pairs.
        pairs: row draws for each kind (pairs that cross an episode, or are not far, are
            dropped, so fewer are scored).
        generator: for the draws.

    Returns:
        ``near_joined``, ``far_joined``, ``near_pairs``, ``far_pairs`` and ``max_step``.

    Raises:
        KeyError: without the keys above.
        ValueError: for ``near_steps < 1``, ``pairs < 1``, or data in which no pair of a kind
            can be drawn.

    Examples:
        >>> from tensordict import TensorDict
        >>> xy = torch.stack([torch.arange(200.0) * 0.1, torch.zeros(200)], -1)
        >>> data = TensorDict(observation=xy, achieved_goal=xy,
        ...                   episode=torch.zeros(200, dtype=torch.long), batch_size=[200])
        >>> gen = torch.Generator().manual_seed(0)
        >>> report = check_step_distance(EuclideanDistance(step_size=0.1), data,
        ...                              max_edge_length=15.0, generator=gen)
        >>> report["near_joined"], report["far_joined"]
        (1.0, 0.0)
    """
    if near_steps < 1 or pairs < 1:
        raise ValueError(f"need near_steps >= 1 and pairs >= 1, got {near_steps}, {pairs}")
    for key in ("observation", "achieved_goal", "episode"):
        if key not in data.keys():
            raise KeyError(f"check_step_distance needs {key!r} in the data")
    obs, goal = data["observation"], data["achieved_goal"].float()
    episode = data["episode"].reshape(-1)
    n = episode.shape[0]
    top = max_goal_step(data)
    i = torch.randint(n, (pairs,), generator=generator)
    j = (i + torch.randint(1, near_steps + 1, (pairs,), generator=generator)).clamp_max(n - 1)
    same = episode[j] == episode[i]
    i, j = i[same], j[same]
    a = torch.randint(n, (pairs,), generator=generator)
    b = torch.randint(n, (pairs,), generator=generator)
    far = (goal[a] - goal[b]).norm(dim=-1) / top > max_edge_length
    a, b = a[far], b[far]
    if i.numel() == 0 or a.numel() == 0:
        raise ValueError(
            f"no {'near' if i.numel() == 0 else 'far'} pairs in the data "
            f"({n} transitions, top speed {top:.4g} per step)"
        )
    with torch.no_grad():
        near_d = _squeeze_rows(distance(obs[i], goal[j]), i.numel())
        far_d = _squeeze_rows(distance(obs[a], goal[b]), a.numel())
    return {
        "near_joined": float((near_d <= max_edge_length).float().mean()),
        "far_joined": float((far_d <= max_edge_length).float().mean()),
        "near_pairs": int(i.numel()),
        "far_pairs": int(a.numel()),
        "max_step": top,
    }
