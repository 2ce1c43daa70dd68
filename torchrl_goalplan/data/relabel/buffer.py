"""Goal relabelling for offline goal-conditioned RL: hindsight and negative goal samplers.

The strategies follow the papers this package implements:

* MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373): half of each batch takes
  the state ``Delta ~ Geometric(p=0.3)`` steps ahead in the same episode ("positives", offset
  at least 1, clamped to the episode end), half takes a state of *another* episode whose
  proprioceptive part is a nearest neighbour of the current one ("negatives").
* GOPlan (Wang et al., 2023) and WGCSL: goals are achieved goals drawn uniformly from the future
  of the same episode, with relabelling probability 1.
* HER (Andrychowicz et al., 2017): future / final / episode / random.

TorchRL's :class:`~torchrl.data.HERReplayBuffer` covers HER's four strategies but cannot express
what the papers above need, so :class:`GoalRelabelReplayBuffer` extends TorchRL's
:class:`~torchrl.data.TensorDictReplayBuffer` instead of subclassing it:

* its ``"future"`` offset is uniform and may be 0 (the goal can be the current state), and
  there is no geometric offset;
* one strategy per buffer: no mixing of several strategies within a batch, and no negatives;
* the goal is read from the current state of the goal transition, so the episode's final
  state (``("next", achieved_goal)`` of the last transition) can never be a goal;
* episode bounds come from a ``searchsorted`` per batch and the relabelling runs *after* the
  buffer's transforms; only 1-d storages are supported.

Here, episode bounds are precomputed per stored transition (one gather per batch), states are
numbered so that ``s_{t+1}`` is ``("next", key)`` at transition ``t``, several strategies share
a batch with fixed fractions, and multi-dimensional storages (e.g. ``[num_envs, time]``) are
read through a flat view.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler, Sampler

from torchrl_goalplan import compat
from torchrl_goalplan.data.relabel.strategies import (
    EpisodeBounds,
    GoalStrategy,
    _data_device,
    _next,
)
from torchrl_goalplan.data.relabel.success import ThresholdSuccess

__all__ = ["GoalRelabeler", "GoalRelabelReplayBuffer"]


def _normalise_strategies(
    strategies: Mapping[GoalStrategy, float] | Sequence[tuple[GoalStrategy, float]],
) -> list[tuple[GoalStrategy, float]]:
    items = list(strategies.items()) if isinstance(strategies, Mapping) else list(strategies)
    if not items:
        raise ValueError("At least one goal strategy is needed.")
    out = []
    for item in items:
        if not (isinstance(item, tuple) and len(item) == 2):
            raise TypeError(f"Strategies are (GoalStrategy, fraction) pairs, got {item!r}.")
        strategy, frac = item
        if not isinstance(strategy, GoalStrategy):
            raise TypeError(f"{strategy!r} is not a GoalStrategy.")
        if not 0.0 <= float(frac) <= 1.0:
            raise ValueError(f"Fraction of {strategy!r} must be in [0, 1], got {frac}.")
        out.append((strategy, float(frac)))
    total = sum(f for _, f in out)
    if total > 1.0 + 1e-6:
        raise ValueError(f"Strategy fractions sum to {total} > 1.")
    return out


def _split_counts(fracs: Sequence[float], batch: int) -> list[int]:
    """Per-strategy counts that sum to ``round(sum(fracs) * batch)`` (largest remainder)."""
    raw = [f * batch for f in fracs]
    counts = [math.floor(r + 1e-9) for r in raw]
    missing = round(sum(raw)) - sum(counts)
    order = sorted(range(len(raw)), key=lambda i: counts[i] - raw[i])
    for i in order[:missing]:
        counts[i] += 1
    return counts


class GoalRelabeler:
    """Relabels the goals of a batch of transitions, vectorised, with mixed strategies.

    The batch is split into consecutive slices, one per strategy, of sizes
    ``round(fraction * batch)`` (largest remainder, so the fractions hold exactly per batch);
    what the fractions leave keeps its stored goal. For each relabelled transition, every
    ``goal_keys`` pair ``dest <- src`` writes the goal state's ``src`` into ``dest`` (and into
    ``("next", dest)`` if present), then success, reward and done are recomputed:

    * ``("next", "success") = success_fn(batch)`` (bool, ``(*B, 1)``);
    * ``("next", "reward") = reward_fn(batch)``, by default ``success`` as float (0/1);
    * with ``terminate_on_success``, ``("next", "terminated") = success`` (the goal-reaching
      MDP of MBOLD) and ``("next", "done") = terminated | truncated``.

    Diagnostics go into ``"goal_info"``: ``"strategy"`` (index into ``strategies``, ``-1`` for
    kept goals), ``"index"`` (flat index of the goal's transition), ``"from_next"`` and
    ``"offset"`` (steps from ``s_t`` to the goal for same-episode goals, ``-1`` otherwise;
    the regression target of temporal-distance baselines).

    Args:
        strategies: ``{strategy: fraction}`` or a sequence of such pairs.

    Keyword Args:
        goal_keys: ``{dest: src}``; default ``{"desired_goal": "achieved_goal"}``. For image
            goals add ``"goal_pixels": "pixels"``.
        success_fn: callable on the relabelled batch returning bool ``(*B, 1)``. Default:
            :class:`ThresholdSuccess` (0.05) on ``("next", "achieved_goal")`` vs
            ``"desired_goal"``.
        reward_fn: callable on the batch (with ``("next", "success")`` set) returning the
            reward ``(*B, 1)``; default ``success.float()``.
        terminate_on_success: make reaching the relabelled goal terminal.
        episode_key: episode id key (``None``: use ``end_key``).
        end_key: done key used when ``episode_key`` is absent.
        pack: keep a packed copy of the stored transitions (one ``(N, row_bytes)`` uint8
            tensor) so that :meth:`gather` reads a batch with one ``index_select`` instead of
            one per key (about 10x faster for 1M transitions of ~20 keys; it doubles the
            memory of the data). ``None`` (default) packs in-memory data up to 4 GiB and never
            memory-mapped data.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.data import (
        ...     FutureGeometricGoals, GoalRelabeler, ThresholdSuccess)
        >>> n = 20
        >>> data = TensorDict({
        ...     "achieved_goal": torch.arange(n, dtype=torch.float32)[:, None],
        ...     "desired_goal": torch.zeros(n, 1), "episode": torch.arange(n) // 10,
        ...     "next": {"achieved_goal": torch.arange(1, n + 1, dtype=torch.float32)[:, None],
        ...              "reward": torch.zeros(n, 1), "done": torch.zeros(n, 1, dtype=torch.bool)},
        ... }, [n])
        >>> relabeler = GoalRelabeler({FutureGeometricGoals(0.3): 1.0},
        ...     success_fn=ThresholdSuccess(0.5))
        >>> idx = torch.arange(n)
        >>> out = relabeler(data, idx)
        >>> bool((out["desired_goal"] > out["achieved_goal"]).all())
        True
    """

    def __init__(
        self,
        strategies: Mapping[GoalStrategy, float] | Sequence[tuple[GoalStrategy, float]],
        *,
        goal_keys: Mapping[NestedKey, NestedKey] | None = None,
        success_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
        reward_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
        terminate_on_success: bool = False,
        episode_key: NestedKey | None = "episode",
        end_key: NestedKey = ("next", "done"),
        pack: bool | None = None,
    ) -> None:
        self.strategies = _normalise_strategies(strategies)
        self.pack = pack
        self._pack: torch.Tensor | None = None
        self._goal_packs: dict[NestedKey, torch.Tensor] = {}
        self._groups: list[
            tuple[torch.dtype, int, int, list[int], list[tuple[NestedKey, torch.Size]]]
        ] = []
        self.goal_keys = (
            dict(goal_keys) if goal_keys is not None else {"desired_goal": "achieved_goal"}
        )
        if not self.goal_keys:
            raise ValueError("goal_keys must name at least one (dest, src) pair.")
        self.success_fn = success_fn if success_fn is not None else ThresholdSuccess(0.05)
        self.reward_fn = reward_fn
        self.terminate_on_success = terminate_on_success
        self.episode_key = episode_key
        self.end_key = end_key
        self.bounds: EpisodeBounds | None = None
        self._cache_key: tuple | None = None

    # -- preparation -------------------------------------------------------------------------
    def prepare(
        self,
        data: TensorDictBase,
        *,
        cache_key: tuple | None = None,
        row_length: int | None = None,
        cursor: int | None = None,
    ) -> None:
        """Computes episode bounds and strategy tables for ``data`` (flat, ``[N]``).

        Skipped when ``cache_key`` equals the one of the previous call. Raises clear errors
        when keys are missing or the data is empty.
        """
        if cache_key is not None and cache_key == self._cache_key:
            return
        if data.ndim != 1:
            raise ValueError(f"GoalRelabeler needs flat data of batch size [N], got {data.shape}.")
        if data.shape[0] == 0:
            raise ValueError("Cannot relabel goals from an empty dataset.")
        missing = [
            (role, key)
            for dest, src in self.goal_keys.items()
            for role, key in (("goal source", src), ("goal source (next)", _next(src)))
            if key not in data.keys(True, True)
        ]
        if missing:
            raise KeyError(
                "Goal relabelling needs these keys, absent from the data: "
                + ", ".join(f"{role} {key!r}" for role, key in missing)
                + f". Present keys: {sorted(map(str, data.keys(True, True)))}."
            )
        for dest, src in self.goal_keys.items():
            cur, nxt, old = data.get(src), data.get(_next(src)), data.get(dest, None)
            if cur.shape[1:] != nxt.shape[1:] or cur.dtype != nxt.dtype:
                raise ValueError(
                    f"Goal source {src!r} is {cur.dtype} {tuple(cur.shape[1:])} but "
                    f"{_next(src)!r} is {nxt.dtype} {tuple(nxt.shape[1:])}: they must match."
                )
            if old is not None and (old.shape[1:] != cur.shape[1:] or old.dtype != cur.dtype):
                raise ValueError(
                    f"Goal {dest!r} is stored as {old.dtype} {tuple(old.shape[1:])} but its "
                    f"source {src!r} is {cur.dtype} {tuple(cur.shape[1:])}: relabelled goals "
                    "must have the shape and dtype of the stored ones."
                )
        self.bounds = EpisodeBounds.from_data(
            data,
            episode_key=self.episode_key,
            end_key=self.end_key,
            row_length=row_length,
            cursor=cursor,
        )
        for strategy, _ in self.strategies:
            strategy.prepare(data, self.bounds)
        self._build_packs(data)
        self._cache_key = cache_key

    def _build_packs(self, data: TensorDictBase) -> None:
        """Copies every stored leaf, as raw bytes, into one ``(N, row_bytes)`` uint8 tensor.

        One ``index_select`` of whole rows then reads a batch: on 1M transitions of ~20 keys it
        is about 10x faster than one gather per key (and far faster than one per dtype, as
        ``index_select`` of narrow bool / int64 columns is slow on CPU). The leaves are laid out
        by dtype, each dtype's columns side by side from a multiple of 8 bytes, so a gathered
        batch is cut back into its leaves with one dtype view and one split per dtype, not
        three tensor ops per leaf (the Python cost of a batch of ~13 small leaves).
        """
        self._pack, self._groups, self._goal_packs = None, [], {}
        leaves = [(key, data.get(key)) for key in data.keys(True, True)]
        pack = self.pack
        if pack is None:
            nbytes = sum(v.numel() * v.element_size() for _, v in leaves)
            memmap = bool(getattr(data, "is_memmap", lambda: False)())
            pack = not memmap and nbytes <= 4 * 2**30
        if not pack or not all(type(v) is torch.Tensor for _, v in leaves):
            return
        devices = {v.device for _, v in leaves}
        if len(devices) > 1:  # leaves on several devices: gathered per key
            return
        device = devices.pop() if devices else _data_device(data)
        n = data.shape[0]
        by_dtype: dict[torch.dtype, list[tuple[NestedKey, torch.Tensor]]] = {}
        for key, value in leaves:
            by_dtype.setdefault(value.dtype, []).append((key, value))
        offset, columns = 0, []
        for dtype, group in by_dtype.items():
            flat = [value.reshape(n, -1) for _, value in group]
            sizes = [f.shape[1] for f in flat]
            raw = torch.cat(flat, 1).contiguous().view(torch.uint8)
            columns.append((offset, raw))
            self._groups.append(
                (dtype, offset, offset + raw.shape[1], sizes, [(k, v.shape[1:]) for k, v in group])
            )
            offset += -(-raw.shape[1] // 8) * 8
        # the goal sources of the current and the next state side by side: one small gather
        for src in self.goal_keys.values():
            cur, nxt = data.get(src).reshape(n, -1), data.get(_next(src)).reshape(n, -1)
            if cur.dtype == nxt.dtype and cur.shape == nxt.shape:
                self._goal_packs[src] = torch.cat([cur, nxt], 1)
        packed = torch.zeros(n, max(offset, 8), dtype=torch.uint8, device=device)
        for start, raw in columns:
            packed[:, start : start + raw.shape[1]] = raw
        self._pack = packed
        # nested layout for building batches without per-key validation
        self._tree: dict = {}
        i = 0
        for *_, keys in self._groups:
            for key, _shape in keys:
                key = (key,) if isinstance(key, str) else key
                node = self._tree
                for part in key[:-1]:
                    node = node.setdefault(part, {})
                node[key[-1]] = i
                i += 1

    def gather(self, data: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
        """Returns ``data[index]`` (a new TensorDict), from the packed copy when there is one.

        Args:
            data: the flat ``[N]`` TensorDict passed to :meth:`prepare`.
            index: ``(B,)`` int64 flat indices.

        Returns:
            The batch, with the stored keys; its leaves are views of one gathered block.
        """
        if self._pack is None:
            return data[index]
        rows = self._pack.index_select(0, index)
        b = index.shape[0]
        values: list[torch.Tensor] = []
        for dtype, start, stop, sizes, keys in self._groups:
            parts = rows[:, start:stop].view(dtype).split(sizes, 1)
            values.extend(
                part if len(shape) == 1 else part.reshape(b, *shape)
                for part, (_, shape) in zip(parts, keys, strict=True)
            )
        batch_size = index.shape
        device = data.device

        def build(node: dict) -> TensorDict:
            source = {
                name: build(child) if isinstance(child, dict) else values[child]
                for name, child in node.items()
            }
            return TensorDict._new_unsafe(source, batch_size=batch_size, device=device)

        return build(self._tree)

    # -- relabelling -------------------------------------------------------------------------
    def __call__(
        self,
        data: TensorDictBase,
        index: torch.Tensor,
        batch: TensorDictBase | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """Relabels ``batch = data[index]`` (gathered here when not given) in place.

        Args:
            data: flat ``[N]`` TensorDict of stored transitions (read-only here).
            index: ``(B,)`` int64 flat indices of the batch's transitions in ``data``.
            batch: ``data[index]``, if already gathered.

        Keyword Args:
            generator: random generator for reproducible sampling.

        Returns:
            The relabelled batch.
        """
        if self.bounds is None or self.bounds.start.shape[0] != data.shape[0]:
            self.prepare(data)
        bounds = self.bounds
        if batch is None:
            batch = self.gather(data, index)
        b = index.shape[0]
        counts = _split_counts([f for _, f in self.strategies], b)
        n_rel = sum(counts)
        device = index.device
        if len(self.strategies) == 1 and n_rel == b:  # one strategy for the whole batch
            strategy = self.strategies[0][0]
            goal_idx, from_next = strategy.sample(index, bounds, generator)
            strategy_id = torch.zeros_like(index)
            if strategy.same_episode:
                offset = goal_idx + from_next - index
            else:
                offset = torch.full_like(index, -1)
        else:
            strategy_id = torch.full((b,), -1, dtype=torch.long, device=device)
            goal_idx = torch.full_like(index, -1)
            from_next = torch.zeros(b, dtype=torch.bool, device=device)
            same_ep = torch.zeros(b, dtype=torch.bool, device=device)
            start = 0
            for sid, ((strategy, _), c) in enumerate(zip(self.strategies, counts, strict=True)):
                if c == 0:
                    continue
                sl = slice(start, start + c)
                j, nxt = strategy.sample(index[sl], bounds, generator)
                goal_idx[sl] = j
                from_next[sl] = nxt
                strategy_id[sl] = sid
                same_ep[sl] = strategy.same_episode
                start += c
            offset = torch.where(same_ep, goal_idx + from_next - index, -1)
        whole = n_rel == b
        gi, fn = (goal_idx, from_next) if whole else (goal_idx[:n_rel], from_next[:n_rel])
        for dest, src in self.goal_keys.items():
            cur, nxt = self._gather_goal_states(data, src, gi)
            goal = torch.where(fn.view(-1, *([1] * (cur.ndim - 1))), nxt, cur)
            self._write(batch, dest, goal, n_rel)
            if batch.get(_next(dest), None) is not None:
                self._write(batch, _next(dest), goal, n_rel)
        batch.set(
            "goal_info",
            TensorDict._new_unsafe(
                {
                    "strategy": strategy_id,
                    "index": goal_idx,
                    "from_next": from_next,
                    "offset": offset,
                },
                batch_size=batch.batch_size,
                device=batch.device,
            ),
        )
        self._recompute(batch, n_rel)
        return batch

    @staticmethod
    def _write(batch: TensorDictBase, key: NestedKey, value: torch.Tensor, n_rel: int) -> None:
        """Writes ``value`` as the first ``n_rel`` rows of ``batch[key]`` (the rest kept).

        Replaces the entry (cheaper than writing into a strided view of the gathered rows).
        """
        old = batch.get(key, None)
        if old is not None and value.dtype != old.dtype:
            value = value.to(old.dtype)
        if n_rel == batch.shape[0]:
            batch.set(key, value)
        elif old is None:
            batch.set(
                key, torch.cat([value, value.new_zeros((batch.shape[0] - n_rel, *value.shape[1:]))])
            )
        else:
            batch.set(key, torch.cat([value, old[n_rel:]]))

    def _gather_goal_states(
        self, data: TensorDictBase, src: NestedKey, index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(data[src][index], data["next", src][index])``, from one gather when packed."""
        pack = self._goal_packs.get(src)
        if pack is None:
            return (
                data.get(src).index_select(0, index),
                data.get(_next(src)).index_select(0, index),
            )
        rows = pack.index_select(0, index)
        shape = data.get(src).shape[1:]
        cur, nxt = rows.chunk(2, dim=1)
        return cur.reshape(-1, *shape), nxt.reshape(-1, *shape)

    def _recompute(self, batch: TensorDictBase, n_rel: int) -> None:
        """Success, reward (and with ``terminate_on_success`` done) of the first ``n_rel`` rows."""
        b = batch.shape[0]
        if n_rel == 0:
            return
        # success on the whole batch (cheaper than slicing a TensorDict), kept for n_rel rows
        success = self.success_fn(batch).reshape(b, 1)
        if success.dtype != torch.bool:
            success = success.bool()
        if n_rel != b:
            success = success[:n_rel]
        self._write(batch, ("next", "success"), success, n_rel)
        if self.reward_fn is None:
            reward = success.float()
        else:
            reward = self.reward_fn(batch).reshape(b, 1)[:n_rel]
        self._write(batch, ("next", "reward"), reward, n_rel)
        if self.terminate_on_success:
            self._write(batch, ("next", "terminated"), success, n_rel)
            trunc = batch.get(("next", "truncated"), None)
            done = success if trunc is None else success | trunc[:n_rel].bool()
            self._write(batch, ("next", "done"), done, n_rel)


class GoalRelabelReplayBuffer(TensorDictReplayBuffer):
    """A TorchRL replay buffer that relabels goals at sample time with mixed strategies.

    It is a :class:`~torchrl.data.TensorDictReplayBuffer` (any storage, sampler, writer and
    transform; ``extend``, ``sample``, ``state_dict`` as usual) whose sampled batches pass through
    a :class:`GoalRelabeler` *before* the buffer's transforms. Episodes must be stored
    contiguously (as :func:`~torchrl_goalplan.data.load_lerobot_dataset` and TorchRL's
    collectors do); the bounds and strategy tables (e.g. the negative-goal neighbours) are
    recomputed only when the storage changes. Multi-dimensional storages (``ndim > 1``) are read
    through a flat view whose rows are separate episodes. Why not
    :class:`~torchrl.data.HERReplayBuffer`: see this module's docstring.

    Args:
        strategies: ``{strategy: fraction}``; see :class:`GoalRelabeler`.

    Keyword Args:
        goal_keys, success_fn, reward_fn, terminate_on_success, episode_key, end_key, pack:
            see :class:`GoalRelabeler`.
        sampler: the transition sampler; default :class:`~torchrl.data.RandomSampler`. A
            :class:`~torchrl.data.PrioritizedSampler` works as in any TorchRL buffer
            (``update_priority`` with the sampled ``"index"``).
        **kwargs: forwarded to :class:`~torchrl.data.TensorDictReplayBuffer` (``storage``,
            ``batch_size``, ``transform``, ...).

    Raises:
        PrioritizedSamplingUnavailableError: if a prioritized sampler is passed but TorchRL's
            C++ extension does not load with the installed torch (see
            :func:`torchrl_goalplan.compat.check_prioritized_sampling`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> from torchrl_goalplan.data import (
        ...     FutureGeometricGoals, GoalRelabelReplayBuffer, ProprioNeighborGoals)
        >>> n = 100
        >>> data = TensorDict({
        ...     "observation": torch.randn(n, 4), "proprio": torch.randn(n, 2),
        ...     "achieved_goal": torch.randn(n, 3), "desired_goal": torch.zeros(n, 3),
        ...     "action": torch.randn(n, 2), "episode": torch.arange(n) // 10,
        ...     "next": {"achieved_goal": torch.randn(n, 3), "observation": torch.randn(n, 4),
        ...              "reward": torch.zeros(n, 1), "done": torch.zeros(n, 1, dtype=torch.bool)},
        ... }, [n])
        >>> rb = GoalRelabelReplayBuffer(
        ...     {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(1): 0.5},
        ...     storage=LazyTensorStorage(n), batch_size=8)
        >>> _ = rb.extend(data)
        >>> batch = rb.sample()
        >>> batch["goal_info", "strategy"].tolist()
        [0, 0, 0, 0, 1, 1, 1, 1]
    """

    def __init__(
        self,
        strategies: Mapping[GoalStrategy, float] | Sequence[tuple[GoalStrategy, float]],
        *,
        goal_keys: Mapping[NestedKey, NestedKey] | None = None,
        success_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
        reward_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
        terminate_on_success: bool = False,
        episode_key: NestedKey | None = "episode",
        end_key: NestedKey = ("next", "done"),
        pack: bool | None = None,
        sampler: Sampler | None = None,
        **kwargs: Any,
    ) -> None:
        if compat.is_prioritized_sampler(sampler):
            compat.check_prioritized_sampling()
        super().__init__(sampler=sampler if sampler is not None else RandomSampler(), **kwargs)
        self.relabeler = GoalRelabeler(
            strategies,
            goal_keys=goal_keys,
            success_fn=success_fn,
            reward_fn=reward_fn,
            terminate_on_success=terminate_on_success,
            episode_key=episode_key,
            end_key=end_key,
            pack=pack,
        )

    def _flat_storage(self) -> tuple[TensorDictBase, int | None, int | None, tuple]:
        """A flat ``[N]`` view of the stored data with its row length and write cursor.

        A storage of ``ndim > 1`` holds time along its first dimension and parallel streams
        (e.g. environments) along the others: streams are laid one after the other, each a run
        of episodes ``row_length`` long.
        """
        storage = self._storage
        if len(storage) == 0:
            raise RuntimeError("Cannot sample goals from an empty replay buffer.")
        full = storage._storage
        ndim = getattr(storage, "ndim", 1)
        filled = storage._len_along_dim0
        key = (filled, self.write_count, id(full))
        cached = getattr(self, "_flat_cache", None)
        if cached is not None and cached[-1] == key:
            return cached  # the flat view (a copy for ndim > 1) is rebuilt only on writes
        cursor = None
        if ndim > 1:
            data = full[:filled]
            flat = data.permute(*range(1, ndim), 0).contiguous().reshape(-1)
            row_length = filled
        else:
            flat = full[:filled] if full.shape[0] != filled else full
            row_length = None
            if getattr(storage, "_is_full", False):
                last = getattr(storage, "_last_cursor", None)
                if isinstance(last, torch.Tensor):
                    last = int(last.reshape(-1)[-1]) + 1
                elif isinstance(last, slice):
                    last = last.stop
                cursor = last
        self._flat_cache = (flat, row_length, cursor, key)
        return self._flat_cache

    def _flat_index(self, index: torch.Tensor | tuple[torch.Tensor, ...]) -> torch.Tensor:
        if not isinstance(index, tuple):
            return torch.as_tensor(index)
        # (time, stream_1, ...) -> stream-major flat index, matching _flat_storage
        shape = self._storage._storage.shape
        filled = self._storage._len_along_dim0
        flat = torch.zeros_like(index[1])
        for dim in range(1, len(index)):
            flat = flat * shape[dim] + index[dim]
        return flat * filled + index[0]

    def _sample(self, batch_size: int) -> tuple[Any, dict]:
        with self._replay_lock, self._write_lock:
            index, info = self._sampler.sample(self._storage, batch_size)
            info["index"] = index
            flat, row_length, cursor, key = self._flat_storage()
            self.relabeler.prepare(flat, cache_key=key, row_length=row_length, cursor=cursor)
            flat_index = self._flat_index(index).to(_data_device(flat))
            data = self.relabeler(flat, flat_index, generator=self._rng)
        data = self._collate_fn(data)
        if self._transform is not None and len(self._transform):
            with data.unlock_():
                data = self._transform(data)
        return data, info
