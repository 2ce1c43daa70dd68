"""Goal strategies: which state of the dataset becomes the goal of a transition.

States of an episode of ``T`` transitions are ``s_0 ... s_T``; ``s_{t+1}`` is ``("next", key)``
of transition ``t``. A strategy maps transition indices to goal states, vectorised over the
batch; :class:`~torchrl_goalplan.data.GoalRelabeler` mixes them. References: MBOLD (Tian et al.,
ICLR 2021, https://arxiv.org/abs/2012.15373) for the geometric positives and proprio negatives;
HER (Andrychowicz et al., NeurIPS 2017) for future / final / episode / random.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_goalplan._sampling import draw
from torchrl_goalplan.data.relabel.knn import cross_episode_neighbors

__all__ = [
    "EpisodeBounds",
    "GoalStrategy",
    "FutureGeometricGoals",
    "FutureUniformGoals",
    "OGBenchTrajectoryGoals",
    "FinalGoals",
    "EpisodeGoals",
    "RandomGoals",
    "ProprioNeighborGoals",
]


def _next(key: NestedKey) -> tuple:
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


@dataclass
class EpisodeBounds:
    """First and last flat transition index of the episode of every stored transition.

    Attributes:
        start: ``(N,)`` int64, index of the first transition of each row's episode.
        end: ``(N,)`` int64, index of the last transition of each row's episode.
        episode: ``(N,)`` int64, an episode id per row (consecutive runs get distinct ids).
    """

    start: torch.Tensor
    end: torch.Tensor
    episode: torch.Tensor

    @classmethod
    def from_data(
        cls,
        data: TensorDictBase,
        *,
        episode_key: NestedKey | None = "episode",
        end_key: NestedKey = ("next", "done"),
        row_length: int | None = None,
        cursor: int | None = None,
    ) -> EpisodeBounds:
        """Computes the bounds from a flat TensorDict of transitions stored episode by episode.

        Episodes are the maximal runs of equal ``episode_key`` values when that key is present,
        else the runs closed by ``end_key`` (``done``; ``terminated`` and ``truncated`` beside
        it count too). ``row_length`` adds a boundary every ``row_length`` rows (the rows of a
        multi-dimensional storage), ``cursor`` one before a circular buffer's write position.

        Args:
            data: TensorDict with batch size ``[N]``.

        Keyword Args:
            episode_key: key of the episode index, or ``None`` to use ``end_key`` only.
            end_key: key of the done flag.
            row_length: length of the storage's last dimension, when flattened.
            cursor: write cursor of a full circular storage.

        Returns:
            The bounds, on ``data``'s device.

        Raises:
            KeyError: when neither ``episode_key`` nor an end flag is in ``data``.
        """
        n = data.shape[0]
        last = torch.zeros(n, dtype=torch.bool, device=_data_device(data))
        ep = data.get(episode_key, None) if episode_key is not None else None
        if ep is not None:
            ep = ep.reshape(n)
            last[:-1] = ep[1:] != ep[:-1]
        else:
            prefix = end_key[:-1] if isinstance(end_key, tuple) else ()
            flags = [data.get(end_key, None)] + [
                data.get((*prefix, name), None) for name in ("terminated", "truncated")
            ]
            flags = [f.reshape(n).bool() for f in flags if f is not None]
            if not flags:
                raise KeyError(
                    f"Cannot find episode boundaries: neither {episode_key!r} nor {end_key!r} "
                    f"(or terminated/truncated beside it) is in the data; keys are "
                    f"{sorted(map(str, data.keys(True, True)))}."
                )
            for f in flags:
                last |= f
        if row_length is not None:
            last[row_length - 1 :: row_length] = True
        if cursor is not None and 0 < cursor < n:
            last[cursor - 1] = True
        last[-1] = True
        run = torch.cat([last.new_zeros(1, dtype=torch.long), last[:-1].long().cumsum(0)])
        ends = last.nonzero().squeeze(-1)
        starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
        return cls(start=starts[run], end=ends[run], episode=run)


def _data_device(data: TensorDictBase) -> torch.device:
    """``data.device``, else (a TensorDict built without one) the device of its first leaf."""
    if data.device is not None:
        return data.device
    leaf = next(iter(data.values(True, True)), None)
    return leaf.device if isinstance(leaf, torch.Tensor) else torch.device("cpu")


class GoalStrategy:
    """Base class of goal strategies.

    A strategy maps a batch of transition indices ``idx`` to goal *states*, given as a flat
    transition index ``j`` and a flag ``from_next``: the goal is the state ``("next", key)`` of
    transition ``j`` when the flag is set, else the state ``key`` of transition ``j``. Subclasses
    implement :meth:`sample`; everything is vectorised over the batch.
    """

    #: the goal lies in the same episode as the transition (hindsight); ``False`` for negatives
    same_episode: bool = True

    def prepare(self, data: TensorDictBase, bounds: EpisodeBounds) -> None:  # noqa: B027
        """Precomputes whatever the strategy needs from the stored data (called on change)."""

    def sample(
        self,
        idx: torch.Tensor,
        bounds: EpisodeBounds,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(j, from_next)`` for the flat transition indices ``idx``."""
        raise NotImplementedError


def _check_p(p: float) -> float:
    if not 0.0 < p <= 1.0:
        raise ValueError(f"The geometric parameter p must be in (0, 1], got {p}.")
    return float(p)


class FutureGeometricGoals(GoalStrategy):
    """The state ``Delta`` steps ahead, ``Delta ~ Geometric(p)`` on ``{1, 2, ...}`` (MBOLD).

    ``P(Delta = k) = (1 - p)^(k - 1) p``; offsets past the episode end are clamped to its final
    state ``s_T``, as in MBOLD's code. MBOLD uses ``p = 0.3``. With ``max_offset = H`` the
    offset is drawn from the geometric distribution conditioned on ``Delta <= H`` (inverse CDF of
    the truncated distribution, one uniform draw as without it): goals at most ``H`` steps
    ahead, for distances that only need to be right at short range (waypoints).

    Args:
        p: success probability of the geometric distribution, in ``(0, 1]``.
        max_offset: the farthest goal, in steps (``None``: no cap but the episode's end).

    Raises:
        ValueError: if ``p`` is outside ``(0, 1]`` or ``max_offset < 1``.

    Example:
        >>> import torch
        >>> from torchrl_goalplan.data import EpisodeBounds, FutureGeometricGoals
        >>> bounds = EpisodeBounds(torch.zeros(10, dtype=torch.long),
        ...     torch.full((10,), 9), torch.zeros(10, dtype=torch.long))
        >>> j, from_next = FutureGeometricGoals(0.3).sample(torch.arange(10), bounds)
        >>> bool((j >= torch.arange(10)).all() and (j <= 9).all() and from_next.all())
        True
    """

    def __init__(self, p: float = 0.3, max_offset: int | None = None) -> None:
        self.p = _check_p(p)
        if max_offset is not None and max_offset < 1:
            raise ValueError(f"max_offset must be >= 1 or None, got {max_offset}")
        self.max_offset = max_offset

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        u = draw(torch.rand, idx.shape, device=idx.device, generator=generator)
        if self.p == 1.0:
            delta = torch.ones_like(idx)
        elif self.max_offset is None:
            # inverse CDF of Geometric(p) on {1, 2, ...}
            delta = (torch.log1p(-u) / math.log1p(-self.p)).floor().long() + 1
        else:
            # inverse CDF of Geometric(p) conditioned on {1, ..., H}: P(Delta <= H) = 1 - q^H
            mass = -math.expm1(self.max_offset * math.log1p(-self.p))
            delta = (torch.log1p(-u * mass) / math.log1p(-self.p)).floor().long() + 1
            delta = delta.clamp(1, self.max_offset)  # rounding at u -> 1
        # s_{t+delta} is ("next", key) at transition t + delta - 1, at most the episode's last
        j = torch.minimum(idx + delta - 1, bounds.end.index_select(0, idx))
        return j, torch.ones_like(idx, dtype=torch.bool)

    def __repr__(self) -> str:
        cap = "" if self.max_offset is None else f", max_offset={self.max_offset}"
        return f"{type(self).__name__}(p={self.p}{cap})"


class FutureUniformGoals(GoalStrategy):
    """A state drawn uniformly from ``s_{t+1} ... s_T`` of the same episode (GOPlan, WGCSL).

    With ``max_offset = H``, from ``s_{t+1} ... s_{min(t+H, T)}``: goals at most ``H`` steps
    ahead, for controllers and distances that only need to be right at short range (the
    waypoint planner hands them near goals; SoRB, Eysenbach et al. 2019).

    Args:
        max_offset: the farthest goal, in steps (``None``: the episode's end).

    Raises:
        ValueError: if ``max_offset < 1``.

    Example:
        >>> import torch
        >>> from torchrl_goalplan.data import EpisodeBounds, FutureUniformGoals
        >>> bounds = EpisodeBounds(torch.zeros(5, dtype=torch.long),
        ...     torch.full((5,), 4), torch.zeros(5, dtype=torch.long))
        >>> j, _ = FutureUniformGoals().sample(torch.tensor([4, 4]), bounds)
        >>> j.tolist()
        [4, 4]
        >>> j, _ = FutureUniformGoals(max_offset=1).sample(torch.tensor([0, 1, 2]), bounds)
        >>> j.tolist()   # the next state only
        [0, 1, 2]
    """

    def __init__(self, max_offset: int | None = None) -> None:
        if max_offset is not None and max_offset < 1:
            raise ValueError(f"max_offset must be >= 1 or None, got {max_offset}")
        self.max_offset = max_offset

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        span = bounds.end.index_select(0, idx) - idx + 1  # number of future states
        if self.max_offset is not None:
            span = span.clamp_max(self.max_offset)
        u = draw(torch.rand, idx.shape, device=idx.device, generator=generator)
        j = idx + (u * span).long().clamp_max(span - 1)
        return j, torch.ones_like(idx, dtype=torch.bool)

    def __repr__(self) -> str:
        arg = "" if self.max_offset is None else f"max_offset={self.max_offset}"
        return f"{type(self).__name__}({arg})"


class OGBenchTrajectoryGoals(GoalStrategy):
    """OGBench's trajectory goal: ``round(u min(t+1, T-1) + (1-u) (T-1))``, ``u ~ U[0, 1)``.

    The actor goal of OGBench's ``GCDataset.sample`` with ``p_trajgoal = 1`` and
    ``geom_sample = False`` (its GCBC, GCIVL and HIQL configs; Park et al., "OGBench:
    Benchmarking Offline Goal-Conditioned RL", ICLR 2025, https://arxiv.org/abs/2410.20092,
    ``impls/utils/datasets.py``), in this package's layout of ``T`` transitions and ``T + 1``
    states per episode. OGBench reads its files with ``compact_dataset=True``, which marks
    each trajectory's last two states terminal, so its "final state" is ``s_{T-1}``: goals are
    ``s_{t+1} ... s_{T-1}``, the two ends at half weight (the rounding), the last state ``s_T``
    never, and the last transition's own state ``s_{T-1}``. :class:`FutureUniformGoals` draws
    ``s_{t+1} ... s_T`` uniformly instead. Provided so that a run can use the reference's rule
    exactly (``train gcbc --goal-rule ogbench``) and the two can be compared.

    Example:
        >>> import torch
        >>> from torchrl_goalplan.data import EpisodeBounds, OGBenchTrajectoryGoals
        >>> bounds = EpisodeBounds(torch.zeros(4, dtype=torch.long),
        ...     torch.full((4,), 3), torch.zeros(4, dtype=torch.long))
        >>> j, from_next = OGBenchTrajectoryGoals().sample(torch.tensor([2, 3]), bounds)
        >>> j.tolist(), from_next.tolist()   # s_3 (next of 2); the last transition's own s_3
        ([2, 3], [True, False])
    """

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        t = idx - bounds.start.index_select(0, idx)  # position in the episode
        final = bounds.end.index_select(0, idx) - bounds.start.index_select(0, idx)  # T - 1
        u = draw(torch.rand, idx.shape, device=idx.device, generator=generator).double()
        near = torch.minimum(t + 1, final).double()
        state = torch.round(u * near + (1 - u) * final.double()).long()  # s_state, >= t
        ahead = state > t
        # s_state is ("next", key) of transition state - 1; the own state is key of t
        j = torch.where(ahead, idx + (state - t) - 1, idx)
        return j, ahead

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class FinalGoals(GoalStrategy):
    """The episode's final state ``s_T``."""

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        return bounds.end.index_select(0, idx), torch.ones_like(idx, dtype=torch.bool)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class EpisodeGoals(GoalStrategy):
    """A state drawn uniformly from the whole episode, ``s_0 ... s_T`` (HER's "episode")."""

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        start = bounds.start.index_select(0, idx)
        span = bounds.end.index_select(0, idx) - start + 2  # T + 1 states
        u = draw(torch.rand, idx.shape, device=idx.device, generator=generator)
        k = (u * span).long().clamp_max(span - 1)  # state index s_k inside the episode
        from_next = k > 0
        return start + (k - 1).clamp_min(0), from_next

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class RandomGoals(GoalStrategy):
    """A state drawn uniformly from the whole dataset (any episode)."""

    same_episode = False

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        n = bounds.start.shape[0]
        j = draw(torch.randint, n, idx.shape, device=idx.device, generator=generator)
        return j, torch.zeros_like(idx, dtype=torch.bool)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class ProprioNeighborGoals(GoalStrategy):
    """Negative goals: a state of another episode whose proprio key is nearest (MBOLD).

    The neighbour table (``num_neighbors`` nearest rows of other episodes for every stored
    row, the row's own episode excluded, so never the state itself) is built once per change
    of the stored data with :func:`~torchrl_goalplan.data.cross_episode_neighbors`: exact
    chunked search in torch, or FAISS ``IndexIVFFlat`` for large datasets (MBOLD's choice; its
    code takes the 2nd nearest neighbour to skip the state itself, which ``num_neighbors=1``
    with own-episode exclusion matches). A sample picks one of the ``num_neighbors`` uniformly.

    Args:
        num_neighbors: size of the neighbour set sampled from.

    Keyword Args:
        key: the key matched on; only the robot's actuated state, never objects.
        backend: ``"auto"``, ``"torch"`` or ``"faiss"``.
        **search_kwargs: forwarded to :func:`cross_episode_neighbors`.
    """

    same_episode = False

    def __init__(
        self,
        num_neighbors: int = 1,
        *,
        key: NestedKey = "proprio",
        backend: Literal["auto", "torch", "faiss"] = "auto",
        **search_kwargs: Any,
    ) -> None:
        if num_neighbors < 1:
            raise ValueError(f"num_neighbors must be >= 1, got {num_neighbors}.")
        self.num_neighbors = num_neighbors
        self.key = key
        self.backend = backend
        self.search_kwargs = search_kwargs
        self.neighbors: torch.Tensor | None = None

    def prepare(self, data, bounds):  # noqa: D102
        keys = data.get(self.key, None)
        if keys is None:
            raise KeyError(
                f"Negative goals match on {self.key!r}, which is not in the data; keys are "
                f"{sorted(map(str, data.keys(True, True)))}."
            )
        keys = keys.reshape(keys.shape[0], -1)
        self.neighbors, _ = cross_episode_neighbors(
            keys, bounds.episode, self.num_neighbors, backend=self.backend, **self.search_kwargs
        )

    def sample(self, idx, bounds, generator=None):  # noqa: D102
        if self.neighbors is None:
            raise RuntimeError("ProprioNeighborGoals.prepare must run before sample.")
        if self.num_neighbors == 1:
            j = self.neighbors[idx, 0]
        else:
            col = draw(
                torch.randint, self.num_neighbors, idx.shape, device=idx.device, generator=generator
            )
            j = self.neighbors[idx, col]
        return j, torch.zeros_like(idx, dtype=torch.bool)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_neighbors={self.num_neighbors}, key={self.key!r})"
