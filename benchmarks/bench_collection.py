"""Collection speed: env steps per second, policy + env step, and with LeRobot writing.

Usage::

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_collection.py
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_collection.py --envs FetchReach-v4 \
        --num-envs 1 4 --steps 300 --episodes 8
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_collection.py \
        --envs pointmaze-medium-navigate-v0 --policy ogbench_oracle --no-pixels \
        --num-envs 1 8 32 --steps 8000 --episodes 32 --episode-steps 1001

For each task x observation type (states, 64x64 pixels) x env batching (1 env; ``SerialEnv``
of single envs; one vector env, ``make_env(..., num_envs=N)``; ``ParallelEnv``) it prints:

* ``step/s``: env steps per second of ``policy -> env.step_and_maybe_reset`` (``--policy``,
  correlated noise by default), after a warm-up, env construction excluded;
* ``collect/s``: env steps per second of :func:`torchrl_goalplan.data.collect_dataset`, which
  adds building the episodes and writing them with LeRobot (PNG frames for pixels, or AV1
  video with ``--video``); its loop is timed (``CollectionResult.seconds``): ParallelEnv worker
  start and ``finalize`` are included, building the env objects is not.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import sys
import tempfile
import time

import torch  # noqa: F401  (import before MuJoCo creates a GL context)
import torchrl  # noqa: F401

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _env_kwargs(policy):
    return {"dataset_type": "navigate"} if policy == "ogbench_oracle" else {}


def _policy_kwargs(name, policy):
    if policy == "ogbench_oracle":
        return {"task": name, "seed": 0}
    return {"std": 0.6, "seed": 0}


def _make(name, pixels, num_envs, batching, episode_steps, policy):
    from torchrl.envs import ParallelEnv, SerialEnv

    from torchrl_goalplan.envs import make_env

    factory = functools.partial(
        make_env,
        name,
        from_pixels=pixels,
        image_size=64,
        max_episode_steps=episode_steps,
        **_env_kwargs(policy),
    )
    if num_envs == 1:
        return factory(seed=0)
    if batching == "vector":
        return factory(seed=0, num_envs=num_envs)
    cls = ParallelEnv if batching == "parallel" else SerialEnv
    return cls(num_envs, [functools.partial(factory, seed=i) for i in range(num_envs)])


def bench_steps(name, pixels, num_envs, batching, steps, episode_steps, policy_name):
    from torchrl_goalplan.data import make_policy

    env = _make(name, pixels, num_envs, batching, episode_steps, policy_name)
    try:
        policy = make_policy(policy_name, env, **_policy_kwargs(name, policy_name))
        td = env.reset()
        for _ in range(5):  # warm-up (GL context, worker start)
            td = policy(td)
            _, td = env.step_and_maybe_reset(td)
        n_iter = max(1, steps // num_envs)
        t0 = time.perf_counter()
        with torch.no_grad():
            for _ in range(n_iter):
                td = policy(td)
                _, td = env.step_and_maybe_reset(td)
        dt = time.perf_counter() - t0
    finally:
        env.close()
    return n_iter * num_envs / dt


def bench_collect(name, pixels, num_envs, batching, episodes, episode_steps, image_mode, policy):
    from torchrl_goalplan.data import collect_dataset
    from torchrl_goalplan.envs import make_env

    env = name
    if batching == "serial":  # a factory: the collector's SerialEnv (a name gets a vector env)
        env = functools.partial(
            make_env,
            name,
            from_pixels=pixels,
            image_size=64,
            max_episode_steps=episode_steps,
            **_env_kwargs(policy),
        )
    with tempfile.TemporaryDirectory() as tmp:
        res = collect_dataset(
            env,
            policy,
            root=f"{tmp}/ds",
            num_episodes=episodes,
            episode_steps=episode_steps,
            num_envs=num_envs,
            parallel=batching == "parallel",
            from_pixels=pixels,
            image_mode=image_mode,
            policy_kwargs={"task": name} if policy == "ogbench_oracle" else None,
            progress=False,
        )
    return res.env_steps / res.seconds, res.num_frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["FetchReach-v4", "reach-v3"])
    p.add_argument("--num-envs", nargs="+", type=int, default=[1, 4])
    p.add_argument("--steps", type=int, default=400, help="env steps for step/s")
    p.add_argument("--episodes", type=int, default=16, help="episodes for collect/s")
    p.add_argument("--episode-steps", type=int, default=30)
    p.add_argument("--no-pixels", action="store_true")
    p.add_argument("--no-parallel", action="store_true")
    p.add_argument("--policy", default="correlated_noise", help="behaviour policy name")
    p.add_argument("--video", action="store_true", help="also time image_mode='video'")
    p.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: FetchReach-v4 states, 1 env, 20 steps, 2 episodes of 10 steps",
    )
    args = p.parse_args(argv)
    if args.smoke:
        args.envs, args.num_envs, args.steps, args.episodes = ["FetchReach-v4"], [1], 20, 2
        args.episode_steps, args.no_pixels, args.no_parallel, args.video = 10, True, True, False

    print(
        f"# torch {torch.__version__}, torchrl {torchrl.__version__}, {os.cpu_count()} CPUs, "
        f"{platform.processor() or platform.machine()}; episodes of {args.episode_steps} steps"
    )
    header = (
        f"{'env':<28} {'obs':<10} {'batching':<14} {'step/s':>9} {'collect/s':>10} {'frames':>7}"
    )
    print(header)
    print("-" * len(header))
    obs_types = [False] if args.no_pixels else [False, True]
    for name in args.envs:
        for pixels in obs_types:
            modes = [("image", "pixels64")] if pixels else [("image", "states")]
            if pixels and args.video:
                modes.append(("video", "pixels64/v"))
            for n in args.num_envs:
                kinds = ["single"] if n == 1 else ["serial", "vector"]
                if n > 1 and not args.no_parallel:
                    kinds.append("parallel")
                for kind in kinds:
                    batching = "1 env" if n == 1 else f"{kind.capitalize()}x{n}"
                    sps = bench_steps(
                        name, pixels, n, kind, args.steps, args.episode_steps, args.policy
                    )
                    for image_mode, label in modes:
                        cps, frames = bench_collect(
                            name, pixels, n, kind, args.episodes, args.episode_steps, image_mode,
                            args.policy,
                        )  # fmt: skip
                        print(
                            f"{name:<28} {label:<10} {batching:<14} {sps:>9.0f} {cps:>10.0f} "
                            f"{frames:>7}",
                            flush=True,
                        )

    return 0


if __name__ == "__main__":
    sys.exit(main())
