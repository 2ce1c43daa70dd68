"""OGBench's JAX GCBC training, recorded: initial and trained actor, every batch's indices.

The trace side of ``diagnostics/gcbc_shared_init.py`` (issue #32). Run with the JAX venv's
Python, as ``ogbench_calibration.py`` (whose set-up it repeats step for step: ``load_dataset(...,
compact_dataset=True)``, ``GCDataset`` with ``agents/gcbc.py``'s ``get_config()``, ``random`` /
``np.random`` seeded with ``--seed``, ``GCBCAgent.create(--seed, ...)`` on ``sample(1)``, then
``--steps`` of ``dataset.sample(batch_size)`` + ``agent.update``). Nothing of OGBench is copied:
its modules are imported from ``--ogbench-impls``. Recording consumes no random numbers, so the
run is the calibration's run of that seed (the same losses, the same trained policy).

Writes ``--out`` (``.npz``):

* ``init/<name>`` and ``final/<name>``: the actor's Flax arrays (``Dense_i/kernel`` of shape
  ``(in, out)``, ``Dense_i/bias``, ``mean_net/...``) before the first and after the last update;
* ``idxs`` ``(steps, batch)``: the state index of each batch row in the compact layout (every
  state of the file once; ``observations[idxs]``, ``actions[idxs]``);
* ``actor_goal_idxs`` ``(steps, batch)``: the state index whose observation is the row's actor
  goal (``GCDataset.sample_goals``' second call, the first being the value goals);
* ``mse`` ``(steps,)``: OGBench's ``actor/mse`` of each batch (before that batch's update);
* ``train_s`` / ``train_cpu_s``: wall and process-CPU seconds of the training loop.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time


def main(argv: list[str] | None = None) -> int:
    """Train OGBench's GCBC as ``ogbench_calibration.py`` does, recording what it uses."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ogbench-impls", required=True, help="OGBench's impls/ folder")
    p.add_argument("--data", required=True, help="an OGBench .npz (e.g. from `convert`)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--out", required=True, help="the trace (.npz)")
    args = p.parse_args(argv)
    os.environ.setdefault(
        "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, os.path.abspath(args.ogbench_impls))

    import jax
    import numpy as np
    import ogbench
    from agents import gcbc  # OGBench's impls/agents/gcbc.py
    from flax.traverse_util import flatten_dict
    from utils.datasets import Dataset, GCDataset  # OGBench's impls/utils/datasets.py

    config = gcbc.get_config()
    raw = ogbench.utils.load_dataset(args.data, compact_dataset=True)
    dataset = GCDataset(Dataset.create(**raw), config)

    calls: list = []
    original = dataset.sample_goals

    def recording_sample_goals(*a, **k):  # the same draws, their result kept
        out = original(*a, **k)
        calls.append(out)
        return out

    dataset.sample_goals = recording_sample_goals

    random.seed(args.seed)
    np.random.seed(args.seed)
    example = dataset.sample(1)
    agent = gcbc.GCBCAgent.create(args.seed, example["observations"], example["actions"], config)

    def actor_arrays(prefix: str) -> dict:
        flat = flatten_dict(jax.device_get(agent.network.params), sep="/")
        return {f"{prefix}/{k}": np.asarray(v) for k, v in flat.items()}

    arrays = actor_arrays("init")
    n, b = args.steps, config["batch_size"]
    idxs = np.empty((n, b), np.int32)
    goals = np.empty((n, b), np.int32)
    mse = np.empty(n, np.float32)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        calls.clear()
        # sample(b) draws its rows by this very call first when idxs is None: the same stream
        rows = dataset.dataset.get_random_idxs(b)
        batch = dataset.sample(b, idxs=rows)
        _value_goals, actor_goals = calls  # sample() draws the value goals, then the actor's
        idxs[i] = rows
        goals[i] = actor_goals
        agent, info = agent.update(batch)
        mse[i] = float(info["actor/mse"])
        if (i + 1) % 500 == 0:
            print(f"step {i + 1} mse {mse[i]:.4f} {time.perf_counter() - t0:.0f}s", flush=True)
    jax.block_until_ready(agent)
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    arrays.update(actor_arrays("final"))
    np.savez(
        args.out, idxs=idxs, actor_goal_idxs=goals, mse=mse, train_s=train_s,
        train_cpu_s=train_cpu, seed=args.seed, **arrays,
    )  # fmt: skip
    print(f"wrote {args.out}: train {train_s:.0f}s wall, {train_cpu:.0f}s CPU", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
