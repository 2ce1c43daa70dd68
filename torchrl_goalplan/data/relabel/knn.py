"""Nearest-neighbour search across episodes, for negative goals.

MBOLD (Tian et al., ICLR 2021, https://arxiv.org/abs/2012.15373, section 4.2) draws "negative"
goals from *other* trajectories whose robot (proprioceptive) state is close to the current one:
such goals look easy (the arm is already there) but are not reachable by the same action
sequence, which teaches the distance function to attend to the objects. This module builds the
table of those neighbours once, so that sampling a negative goal is a single gather.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

__all__ = ["cross_episode_neighbors"]

_EXACT_AUTO_LIMIT = 60_000


def cross_episode_neighbors(
    keys: torch.Tensor,
    episode: torch.Tensor,
    num_neighbors: int = 1,
    *,
    backend: Literal["auto", "torch", "faiss"] = "auto",
    query_chunk: int = 2048,
    base_chunk: int = 65_536,
    faiss_nlist: int | None = None,
    faiss_nprobe: int = 8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Finds, for every row, its nearest rows that belong to a different episode.

    Rows of the same episode (the row itself included) are never returned. The exact backend
    computes every distance in chunks (``query_chunk x base_chunk`` at a time, merged with
    ``topk``), so memory stays bounded whatever the dataset size; its cost is quadratic in the
    number of rows. The FAISS backend uses an inverted-file index (``IndexIVFFlat`` with
    ``faiss_nlist`` lists, MBOLD's choice) and is approximate; it searches more neighbours than
    asked for and filters out same-episode hits, widening the search for the rows that still
    lack enough.

    Args:
        keys: ``(N, D)`` float tensor of search keys (e.g. the ``"proprio"`` key).
        episode: ``(N,)`` integer tensor of episode ids.
        num_neighbors: how many neighbours to return per row.

    Keyword Args:
        backend: ``"torch"`` (exact), ``"faiss"`` (approximate, for large datasets) or
            ``"auto"`` (exact up to 60,000 rows, FAISS beyond).
        query_chunk: queries processed at once by the exact backend.
        base_chunk: database rows compared at once by the exact backend.
        faiss_nlist: number of inverted lists of the FAISS index; default
            ``max(100, sqrt(N))``. MBOLD used 100 lists over 200k states; growing the number
            with the dataset keeps the search time per query bounded (a deviation for speed:
            with 100 lists, 1M states take minutes instead of seconds).
        faiss_nprobe: lists visited per query by the FAISS index.

    Returns:
        A tuple ``(index, distance)`` of ``(N, num_neighbors)`` tensors on ``keys``' device:
        neighbour row indices (int64) sorted by increasing Euclidean distance, and the
        distances.

    Raises:
        ValueError: on bad shapes, non-finite keys, or when some row has fewer than
            ``num_neighbors`` rows in other episodes.

    Example:
        >>> import torch
        >>> from torchrl_goalplan.data import cross_episode_neighbors
        >>> keys = torch.tensor([[0.0], [0.1], [1.0], [1.05]])
        >>> episode = torch.tensor([0, 0, 1, 1])
        >>> index, dist = cross_episode_neighbors(keys, episode, 1)
        >>> index.squeeze(-1).tolist()
        [2, 2, 1, 1]
    """
    if keys.ndim != 2:
        raise ValueError(f"keys must be (N, D), got shape {tuple(keys.shape)}.")
    if episode.shape != keys.shape[:1]:
        raise ValueError(
            f"episode must be ({keys.shape[0]},) to match keys, got {tuple(episode.shape)}."
        )
    if num_neighbors < 1:
        raise ValueError(f"num_neighbors must be >= 1, got {num_neighbors}.")
    if not torch.isfinite(keys).all():
        raise ValueError("keys contain NaN or infinite values.")
    n = keys.shape[0]
    _, counts = torch.unique(episode, return_counts=True)
    if n - int(counts.max()) < num_neighbors:
        raise ValueError(
            f"Some rows have fewer than num_neighbors={num_neighbors} rows in other episodes "
            f"({counts.numel()} episode(s), {n} rows): negative goals need data from at least "
            "two episodes."
        )
    if backend == "auto":
        backend = "torch" if n <= _EXACT_AUTO_LIMIT else "faiss"
    keys = keys.float()
    if backend == "torch":
        return _exact(keys, episode, num_neighbors, query_chunk, base_chunk)
    if backend == "faiss":
        return _faiss(keys, episode, num_neighbors, faiss_nlist, faiss_nprobe)
    raise ValueError(f"Unknown backend {backend!r}; expected 'auto', 'torch' or 'faiss'.")


def _exact(
    keys: torch.Tensor, episode: torch.Tensor, k: int, query_chunk: int, base_chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    n = keys.shape[0]
    out_idx = torch.empty(n, k, dtype=torch.long, device=keys.device)
    out_dist = torch.empty(n, k, dtype=keys.dtype, device=keys.device)
    sq = (keys * keys).sum(-1)
    for q0 in range(0, n, query_chunk):
        q = keys[q0 : q0 + query_chunk]
        q_ep = episode[q0 : q0 + query_chunk]
        best_d = torch.full((q.shape[0], k), float("inf"), dtype=keys.dtype, device=keys.device)
        best_i = torch.zeros(q.shape[0], k, dtype=torch.long, device=keys.device)
        for b0 in range(0, n, base_chunk):
            b = keys[b0 : b0 + base_chunk]
            # squared distances (Q, B) through one matmul, clamped against rounding below 0
            d = (sq[q0 : q0 + query_chunk, None] + sq[None, b0 : b0 + base_chunk]).addmm_(
                q, b.T, alpha=-2.0
            )
            d.clamp_(min=0.0)
            d.masked_fill_(q_ep[:, None] == episode[None, b0 : b0 + base_chunk], float("inf"))
            kk = min(k, d.shape[1])
            cd, ci = d.topk(kk, dim=1, largest=False)
            cat_d = torch.cat([best_d, cd], 1)
            cat_i = torch.cat([best_i, ci + b0], 1)
            best_d, pos = cat_d.topk(k, dim=1, largest=False)
            best_i = cat_i.gather(1, pos)
        out_idx[q0 : q0 + query_chunk] = best_i
        out_dist[q0 : q0 + query_chunk] = best_d.sqrt()
    return out_idx, out_dist


def _faiss(
    keys: torch.Tensor, episode: torch.Tensor, k: int, nlist: int | None, nprobe: int
) -> tuple[torch.Tensor, torch.Tensor]:
    import faiss  # lazy: start-up time, only the FAISS search needs it

    faiss.omp_set_num_threads(torch.get_num_threads())

    device = keys.device
    x = np.ascontiguousarray(keys.detach().cpu().numpy(), dtype=np.float32)
    ep = episode.detach().cpu().numpy()
    n, dim = x.shape
    if nlist is None:
        nlist = max(100, int(n**0.5))
    nlist = max(1, min(nlist, n // 39))  # FAISS wants >= 39 training points per list
    quantizer = faiss.IndexFlatL2(dim)
    index = faiss.IndexIVFFlat(quantizer, dim, nlist)
    index.train(x)
    index.add(x)
    index.nprobe = min(nprobe, nlist)
    out_idx = np.full((n, k), -1, dtype=np.int64)
    out_dist = np.full((n, k), np.inf, dtype=np.float32)
    todo = np.arange(n)
    # Same-episode rows are the nearest ones in smooth data. Start with a window that skips a
    # short episode (or 32 rows of a long one: a window of a whole 1,000-step episode per query
    # is 12 GB for 1M rows) and double it for the rows that still lack k valid neighbours.
    window = k + min(int(np.bincount(np.unique(ep, return_inverse=True)[1]).mean()), 32) + 1
    while todo.size:
        w = min(window, n)
        last_try = w >= n and index.nprobe >= nlist
        missing = []
        # queries in chunks of at most 2**24 results, so memory stays bounded as w grows
        chunk = max(1, (1 << 24) // w)
        for c0 in range(0, todo.size, chunk):
            rows = todo[c0 : c0 + chunk]
            d, i = index.search(x[rows], w)
            valid = (i >= 0) & (ep[np.clip(i, 0, None)] != ep[rows][:, None])
            take = (valid.sum(1) >= k) | last_try
            vd, vi, vv = d[take], i[take], valid[take]
            # valid hits first; each row is already sorted by distance: a stable sort keeps it
            order = np.argsort(~vv, axis=1, kind="stable")[:, :k]
            sel_valid = np.take_along_axis(vv, order, 1)
            out_idx[rows[take]] = np.where(sel_valid, np.take_along_axis(vi, order, 1), -1)
            out_dist[rows[take]] = np.sqrt(np.maximum(np.take_along_axis(vd, order, 1), 0.0))
            missing.append(rows[~take])
        todo = np.concatenate(missing)
        if w >= n:
            index.nprobe = nlist  # exhaustive search for the rows still lacking neighbours
        window *= 2
    bad = out_idx < 0
    if bad.any():
        raise ValueError(
            f"FAISS found fewer than {k} cross-episode neighbours for {int(bad.any(1).sum())} "
            "rows; use backend='torch' or a larger faiss_nprobe."
        )
    return torch.from_numpy(out_idx).to(device), torch.from_numpy(out_dist).to(device)
