"""The reference side of ``calibrate_gcbc.py``: OGBench's own JAX GCBC, trained and evaluated.

Run with the JAX venv's Python (one with ``jax``, ``flax``, ``optax``, ``distrax``,
``ml_collections`` and the ``ogbench`` pip package), never the project's;
``calibrate_gcbc.py`` starts it. OGBench's training code is not a pip package: its modules are
imported at run time from ``--ogbench-impls`` (the ``impls/`` folder of its public repository),
nothing of it is copied here. What it does, step by step as OGBench's ``impls/main.py`` does:

1. ``ogbench.utils.load_dataset(--data, compact_dataset=True)`` (the layout ``main.py`` gets from
   ``make_env_and_datasets``: every state once, ``valids`` = 0 on each trajectory's final state)
   into ``Dataset.create`` and ``GCDataset`` with ``agents/gcbc.py``'s ``get_config()``;
2. ``random.seed`` / ``np.random.seed(--seed)``, ``GCBCAgent.create(--seed, ...)`` on
   ``GCDataset.sample(1)``;
3. ``--steps`` iterations of ``batch = dataset.sample(batch_size)``,
   ``agent, info = agent.update(batch)``;
4. OGBench's ``utils.evaluation.evaluate`` on each of the env's 5 tasks (``task_id`` 1..5),
   ``--eval-episodes`` episodes each, temperature 0 (``main.py``'s default: the mean action,
   clipped to [-1, 1]), no video episodes; the success of an episode is OGBench's ``success``
   info at its last step (the env ends an episode at the goal, or after 1000 steps).

Writes ``--out`` (JSON): the config, per-task successes, the training loss at the end, and the
wall / process-CPU seconds of training and evaluation. ``--save-params`` also writes the trained
actor's arrays (Flax's parameter tree flattened, ``/``-joined names) to an ``.npz``, so that
another evaluation can run the same policy; ``--eval-episodes 0`` skips the evaluation.
``--steps 2 --eval-episodes 1`` is a tiny check that the pieces fit.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ogbench-impls", required=True, help="OGBench's impls/ folder")
    p.add_argument("--data", required=True, help="an OGBench .npz (e.g. from `convert`)")
    p.add_argument("--env-name", default="pointmaze-medium-navigate-v0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=5000, help="updates")
    p.add_argument("--eval-episodes", type=int, default=50, help="episodes per task")
    p.add_argument("--eval-tasks", type=int, default=None, help="first N tasks (default all)")
    p.add_argument("--batch-size", type=int, default=None, help="default: get_config()'s")
    p.add_argument("--log-every", type=int, default=1000)
    p.add_argument("--core", type=int, default=None, help="pin to this CPU")
    p.add_argument("--out", required=True, help="JSON results file")
    p.add_argument(
        "--save-params", default=None, help="also write the trained actor's arrays (.npz)"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Train OGBench's GCBC on the file, evaluate it by OGBench's protocol, write the JSON."""
    args = parse_args(argv)
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})
    os.environ.setdefault(
        "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, os.path.abspath(args.ogbench_impls))

    import jax
    import numpy as np
    import ogbench
    from agents import gcbc  # OGBench's impls/agents/gcbc.py
    from utils.datasets import Dataset, GCDataset  # OGBench's impls/utils/datasets.py
    from utils.evaluation import evaluate  # OGBench's impls/utils/evaluation.py

    config = gcbc.get_config()
    if args.batch_size is not None:
        config.batch_size = args.batch_size
    raw = ogbench.utils.load_dataset(args.data, compact_dataset=True)
    dataset = GCDataset(Dataset.create(**raw), config)
    env = ogbench.make_env_and_datasets(args.env_name, env_only=True)

    random.seed(args.seed)
    np.random.seed(args.seed)
    example = dataset.sample(1)
    agent = gcbc.GCBCAgent.create(args.seed, example["observations"], example["actions"], config)

    t0, c0 = time.perf_counter(), time.process_time()
    info: dict = {}
    log = []
    for i in range(1, args.steps + 1):
        batch = dataset.sample(config["batch_size"])
        agent, info = agent.update(batch)
        if i % args.log_every == 0 or i == args.steps:
            row = {k: float(v) for k, v in info.items()}
            row.update(step=i, seconds=time.perf_counter() - t0)
            log.append(row)
            print(json.dumps(row), flush=True)
    jax.block_until_ready(agent)
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    if args.save_params:
        from flax.traverse_util import flatten_dict

        flat = flatten_dict(jax.device_get(agent.network.params), sep="/")
        np.savez(args.save_params, **{k: np.asarray(v) for k, v in flat.items()})

    t0, c0 = time.perf_counter(), time.process_time()
    env.reset(seed=args.seed)  # the env's own generator; the tasks' noise uses np.random
    task_infos = env.unwrapped.task_infos
    num_tasks = 0 if args.eval_episodes == 0 else args.eval_tasks or len(task_infos)
    per_task: dict[str, list[int]] = {}
    for task_id in range(1, num_tasks + 1):
        stats, trajs, _ = evaluate(
            agent=agent, env=env, task_id=task_id, config=config,
            num_eval_episodes=args.eval_episodes, num_video_episodes=0, eval_temperature=0,
        )  # fmt: skip
        succ = int(sum(bool(t["info"][-1]["success"]) for t in trajs))
        assert abs(succ / args.eval_episodes - stats["success"]) < 1e-9, (succ, stats)
        lengths = [len(t["action"]) for t in trajs]
        per_task[str(task_id)] = [succ, args.eval_episodes]
        print(
            json.dumps(
                {
                    "task": task_id,
                    "name": task_infos[task_id - 1]["task_name"],
                    "successes": succ,
                    "episodes": args.eval_episodes,
                    "mean_length": float(np.mean(lengths)),
                }
            ),
            flush=True,
        )
    eval_s, eval_cpu = time.perf_counter() - t0, time.process_time() - c0
    result = {
        "side": "ogbench",
        "seed": args.seed,
        "steps": args.steps,
        "env_name": args.env_name,
        "data": os.path.abspath(args.data),
        "dataset_states": int(raw["observations"].shape[0]),
        "config": config.to_dict(),
        "per_task": per_task,
        "successes": sum(s for s, _ in per_task.values()),
        "episodes": sum(n for _, n in per_task.values()),
        "final_train_info": {k: float(v) for k, v in info.items()},
        "log": log,
        "train_s": train_s,
        "train_cpu_s": train_cpu,
        "eval_s": eval_s,
        "eval_cpu_s": eval_cpu,
        "jax": jax.__version__,
        "ogbench": getattr(ogbench, "__version__", "unknown"),
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps({k: result[k] for k in ("successes", "episodes", "train_s", "eval_s")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
