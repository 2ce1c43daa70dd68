"""The reference side of ``bench_peers.py``: OGBench's own JAX agents, timed on request.

Run with the JAX venv's Python (never the project's), with OGBench's ``impls/`` folder (a
checkout of its public repository) on ``--impls``; ``bench_peers.py`` starts it. It loads the
benchmark's ``.npz`` (OGBench's compact layout: ``observations``, ``actions``, ``terminals``,
``valids``) into OGBench's ``Dataset`` / ``GCDataset``, builds the requested agents with their
own ``get_config()`` (sizes and batch overridden to the benchmark's), compiles them, then reads
commands from stdin, one per line, and answers one JSON line each:

* ``run NAME N``: ``N`` iterations of OGBench's training loop for agent ``NAME`` (``main.py``:
  ``batch = dataset.sample(batch_size)``, ``agent, info = agent.update(batch)``), blocked
  until the last update is done; answers ``{"seconds": wall, "cpu_seconds": process CPU}``.
* ``sample N``: ``N`` calls of ``GCDataset.sample(batch_size)`` (GCBC's goal config).
* ``bound N``: ``N`` runs of the bare forward + backward matmuls of one MLP update, jitted.
* ``quit``.

Nothing of OGBench is copied here: its modules are imported from ``--impls`` at run time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main() -> None:
    """Parse the arguments, build the agents, and answer commands until ``quit``."""
    p = argparse.ArgumentParser()
    p.add_argument("--impls", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--agents", nargs="*", default=["gcbc"])
    p.add_argument("--hidden", type=int, nargs="+", default=[512, 512, 512])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--core", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})
    sys.path.insert(0, os.path.abspath(args.impls))

    import jax
    import numpy as np
    from agents import gcbc, gciql, gcivl  # OGBench's impls/agents
    from utils.datasets import Dataset, GCDataset  # OGBench's impls/utils

    np.random.seed(args.seed)
    raw = dict(np.load(args.data))
    fields = {k: raw[k] for k in ("observations", "actions", "terminals", "valids")}
    modules = {"gcbc": gcbc, "gciql": gciql, "gcivl": gcivl}
    agents, datasets, compile_s = {}, {}, {}
    for name in args.agents:
        mod = modules[name]
        cfg = mod.get_config()
        cfg.batch_size = args.batch
        cfg.actor_hidden_dims = tuple(args.hidden)
        if "value_hidden_dims" in cfg:
            cfg.value_hidden_dims = tuple(args.hidden)
        ds = GCDataset(Dataset.create(**{k: v.copy() for k, v in fields.items()}), cfg)
        ex = ds.sample(1)
        agent_cls = {"gcbc": "GCBCAgent", "gciql": "GCIQLAgent", "gcivl": "GCIVLAgent"}[name]
        agent = getattr(mod, agent_cls).create(args.seed, ex["observations"], ex["actions"], cfg)
        t0 = time.perf_counter()
        agent, info = agent.update(ds.sample(args.batch))
        jax.block_until_ready((agent, info))
        compile_s[name] = time.perf_counter() - t0
        agents[name], datasets[name] = agent, ds
    sampler = next(iter(datasets.values()), None)
    if sampler is None:
        sampler = GCDataset(Dataset.create(**fields), gcbc.get_config())

    # the bare matmuls of one update of the actor MLP (forward, then dW and dX per layer)
    in_dim = 2 * fields["observations"].shape[1]
    dims = [in_dim, *args.hidden, fields["actions"].shape[1]]
    key = jax.random.PRNGKey(0)
    ws = [jax.random.normal(key, (dims[i], dims[i + 1])) for i in range(len(dims) - 1)]
    xs = [jax.random.normal(key, (args.batch, d)) for d in dims[:-1]]
    gs = [jax.random.normal(key, (args.batch, d)) for d in dims[1:]]

    @jax.jit
    def matmuls(xs, ws, gs):
        out = [x @ w for x, w in zip(xs, ws, strict=True)]
        out += [x.T @ g for x, g in zip(xs, gs, strict=True)]
        out += [g @ w.T for g, w in zip(gs[1:], ws[1:], strict=True)]
        return out

    jax.block_until_ready(matmuls(xs, ws, gs))
    print(
        json.dumps(
            {
                "ready": True,
                "compile_s": compile_s,
                "jax": jax.__version__,
                "devices": [str(d) for d in jax.devices()],
            }
        ),
        flush=True,
    )
    for line in sys.stdin:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "quit":
            break
        t0, c0 = time.perf_counter(), time.process_time()
        if parts[0] == "run":
            name, n = parts[1], int(parts[2])
            agent, ds, info = agents[name], datasets[name], None
            for _ in range(n):
                agent, info = agent.update(ds.sample(args.batch))
            jax.block_until_ready((agent, info))
            agents[name] = agent
        elif parts[0] == "sample":
            for _ in range(int(parts[1])):
                sampler.sample(args.batch)
        elif parts[0] == "bound":
            out = None
            for _ in range(int(parts[1])):
                out = matmuls(xs, ws, gs)
            jax.block_until_ready(out)
        else:
            print(json.dumps({"error": f"unknown command {line.strip()!r}"}), flush=True)
            continue
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(json.dumps({"seconds": seconds, "cpu_seconds": cpu}), flush=True)


if __name__ == "__main__":
    main()
