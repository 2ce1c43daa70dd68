"""The waypoint graph: nodes from a dataset, weighted edges, all-pairs shortest paths.

See :mod:`torchrl_goalplan.planners.waypoints`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_goalplan.planners.common import as_tensor_callable, check_finite
from torchrl_goalplan.planners.waypoints.distances import _INF, _squeeze_rows

__all__ = [
    "pairwise_distances",
    "farthest_point_sampling",
    "nearest_nodes",
    "select_nodes",
    "floyd_warshall",
    "all_pairs_shortest_paths",
    "WaypointGraph",
]


def pairwise_distances(
    distance: Callable[[Tensor, Tensor], Tensor],
    source: Tensor,
    target: Tensor,
    *,
    chunk_size: int = 1 << 12,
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
        chunk_size: rows per call of the distance (the default keeps a critic's activations
            in the CPU's caches; see docs/waypoints.md).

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
    return torch.nan_to_num(out, nan=_INF, posinf=_INF)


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
        chunk_size: rows per distance call while weighing the ``K^2`` pairs and joining
            goals and states (see :func:`pairwise_distances`).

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
        >>> from torchrl_goalplan.planners.waypoints import EuclideanDistance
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
        chunk_size: int = 1 << 12,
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
            >>> from torchrl_goalplan.planners.waypoints import EuclideanDistance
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

    def edge_summary(self) -> dict[str, float]:
        """How long the graph's edges are in the targets' own space: a check of the distance.

        A learned distance that joins far states (through a wall) shows here before any
        evaluation: its edges span several cells of the achieved-goal space where a sound one's
        stay within about one. Reads only the graph (no evaluation goal is involved).

        Returns:
            ``edges`` (directed, without self-loops), ``edges_per_node``, and the median and
            largest Euclidean distance between the two ends' ``target_key`` entries
            (``edge_target_length_median`` / ``_max``; 0 for a graph without edges).

        Examples:
            >>> from torchrl_goalplan.planners.waypoints import EuclideanDistance
            >>> xy = torch.tensor([[0.0], [1.0], [3.0]])
            >>> g = WaypointGraph(TensorDict(observation=xy, achieved_goal=xy, batch_size=[3]),
            ...                   EuclideanDistance(), max_edge_length=2.5)
            >>> summary = g.edge_summary()                   # 0-1, 1-0, 1-2, 2-1
            >>> summary["edges"], summary["edge_target_length_max"]
            (4, 2.0)
        """
        has = torch.isfinite(self.weights)
        has.fill_diagonal_(False)
        i, j = has.nonzero(as_tuple=True)
        tgt = self.node_target.reshape(self.num_nodes, -1).float()
        length = (tgt[i] - tgt[j]).norm(dim=-1)
        empty = length.numel() == 0
        return {
            "edges": int(length.numel()),
            "edges_per_node": length.numel() / self.num_nodes,
            "edge_target_length_median": 0.0 if empty else float(length.median()),
            "edge_target_length_max": 0.0 if empty else float(length.max()),
        }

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
