r"""Mixed-quality datasets for gymnasium's MuJoCo reward tasks, in the spirit of D4RL medium-replay.

D4RL cannot be downloaded here, so this module makes a comparable dataset with our own tools:
the **replay of a short TorchRL SAC run** (:func:`~torchrl_goalplan.agents.train_sac`;
every episode the learner collected, from its random warm-up to its last policy, as D4RL's
"medium-replay" keeps the replay buffer of a run stopped at a medium score) **plus uniformly random
episodes**, written in LeRobot v3.0 format by :class:`~torchrl_goalplan.data.LeRobotWriter` and
read back with :func:`~torchrl_goalplan.data.load_lerobot_dataset`. Every episode's task string
says where it comes from (``"<env>:sac_replay"`` or ``"<env>:random"``), and the sidecar records
the SAC settings, the episode counts and the average returns.

Command line (run it in its own process: see the thread-pool note in ``docs/tap.md``)::

    MUJOCO_GL=egl torchrl-goalplan reward-data --env Hopper-v5 \
        --sac-steps 30000 --random-episodes 50 --root outputs/hopper_mixed
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from tensordict import TensorDictBase
from torchrl.envs import DoubleToFloat, EnvBase, GymEnv, TransformedEnv

from torchrl_goalplan.agents.sac import EPISODE_KEYS, SACConfig, train_sac
from torchrl_goalplan.data.lerobot.writer import LeRobotWriter

__all__ = [
    "EPISODE_KEYS",
    "MixedDatasetResult",
    "collect_random_episodes",
    "make_mixed_reward_dataset",
    "make_reward_env",
]


def make_reward_env(env_name: str = "Hopper-v5", seed: int | None = None, **kwargs) -> EnvBase:
    """A gymnasium MuJoCo reward task as a TorchRL env with float32 observations.

    Args:
        env_name: a gymnasium id (``Hopper-v5``, ``HalfCheetah-v5``, ``Walker2d-v5`` ...); the
            registered time limit applies (1000 steps for the locomotion tasks).
        seed: seed of the env's reset RNG, or ``None``.
        **kwargs: passed to :class:`~torchrl.envs.GymEnv`.

    Returns:
        ``TransformedEnv(GymEnv(env_name), DoubleToFloat())``.

    Examples:
        >>> env = make_reward_env("InvertedPendulum-v5", seed=0)
        >>> env.rollout(3)["next", "reward"].shape
        torch.Size([3, 1])
    """
    env = TransformedEnv(GymEnv(env_name, **kwargs), DoubleToFloat())
    if seed is not None:
        env.set_seed(seed)
    return env


def _episode_return(episode: TensorDictBase) -> float:
    return float(episode["next", "reward"].sum())


def collect_random_episodes(env: EnvBase, num_episodes: int, max_steps: int = 1000) -> list:
    """Episodes of uniformly random actions.

    Args:
        env: a single TorchRL env.
        num_episodes: how many.
        max_steps: cap on the episode length (the env's own time limit also applies).

    Returns:
        a list of TensorDicts of batch size ``[T]`` with :data:`EPISODE_KEYS`.

    Examples:
        >>> eps = collect_random_episodes(make_reward_env("InvertedPendulum-v5", seed=0), 2)
        >>> len(eps), eps[0]["next", "done"][-1].item()
        (2, True)
    """
    out = []
    for _ in range(num_episodes):
        ro = env.rollout(max_steps, break_when_any_done=True)
        ep = ro.select(*EPISODE_KEYS).clone()
        ep["next", "done"][-1] = True
        ep["next", "truncated"][-1] = ~ep["next", "terminated"][-1]
        out.append(ep)
    return out


@dataclass
class MixedDatasetResult:
    """What :func:`make_mixed_reward_dataset` wrote.

    Attributes:
        root: the dataset folder.
        num_sac_episodes: SAC replay episodes.
        num_random_episodes: random episodes.
        num_frames: transitions written.
        mean_return: average undiscounted return over all episodes.
        sac_returns: return of every SAC episode, in collection order.
        random_returns: return of every random episode.
        seconds: wall time (SAC + random + writing).
    """

    root: Path
    num_sac_episodes: int
    num_random_episodes: int
    num_frames: int
    mean_return: float
    sac_returns: list[float] = field(default_factory=list)
    random_returns: list[float] = field(default_factory=list)
    seconds: float = 0.0


def make_mixed_reward_dataset(
    root: str | Path,
    env_name: str = "Hopper-v5",
    *,
    sac: SACConfig | None = None,
    random_episodes: int = 50,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = False,
) -> MixedDatasetResult:
    """SAC replay + random episodes of a reward task, written as a LeRobot dataset.

    Args:
        root: output folder (must not exist unless ``overwrite``).
        env_name: the gymnasium task.

    Keyword Args:
        sac: the SAC run (:class:`SACConfig`).
        random_episodes: uniformly random episodes added after the replay.
        seed: seed of torch and of the env.
        overwrite: replace an existing dataset at ``root``.
        progress: show progress bars.

    Returns:
        a :class:`MixedDatasetResult`.

    Examples:
        >>> import tempfile
        >>> from torchrl_goalplan.data import load_lerobot_dataset
        >>> root = tempfile.mkdtemp() + "/ds"
        >>> cfg = SACConfig(total_steps=40, init_random_steps=20, batch_size=8, hidden=8)
        >>> res = make_mixed_reward_dataset(root, "InvertedPendulum-v5", sac=cfg,
        ...                                 random_episodes=2)
        >>> data = load_lerobot_dataset(root)
        >>> data.shape[0] == res.num_frames, data["episode"].unique().numel() == (
        ...     res.num_sac_episodes + res.num_random_episodes)
        (True, True)
    """
    t0 = time.perf_counter()
    sac = sac or SACConfig()
    torch.manual_seed(seed)
    env = make_reward_env(env_name, seed=seed)
    _, sac_eps = train_sac(env, sac, progress=progress)
    rand_eps = collect_random_episodes(env, random_episodes)
    env.close()
    sac_ret = [_episode_return(e) for e in sac_eps]
    rand_ret = [_episode_return(e) for e in rand_eps]
    all_ret = sac_ret + rand_ret
    if not all_ret:
        raise ValueError("no complete episode was collected; raise total_steps or random_episodes")
    fps = _fps(env_name)
    metadata: dict[str, Any] = {
        "env": env_name,
        "policy": "sac_replay+random",
        "seed": seed,
        "sac": asdict(sac),
        "num_sac_episodes": len(sac_eps),
        "num_random_episodes": len(rand_eps),
        "mean_return": sum(all_ret) / len(all_ret),
        "mean_sac_return": sum(sac_ret) / max(len(sac_ret), 1),
        "mean_random_return": sum(rand_ret) / max(len(rand_ret), 1),
    }
    example = (sac_eps or rand_eps)[0][0]
    frames = 0
    with LeRobotWriter(
        root, example, fps=fps, task=env_name, metadata=metadata, overwrite=overwrite
    ) as writer:
        for ep in sac_eps:
            writer.add_episode(ep, task=f"{env_name}:sac_replay")
        for ep in rand_eps:
            writer.add_episode(ep, task=f"{env_name}:random")
        frames = writer.num_frames
    return MixedDatasetResult(
        root=Path(root),
        num_sac_episodes=len(sac_eps),
        num_random_episodes=len(rand_eps),
        num_frames=frames,
        mean_return=metadata["mean_return"],
        sac_returns=sac_ret,
        random_returns=rand_ret,
        seconds=time.perf_counter() - t0,
    )


def _fps(env_name: str) -> int:
    env = gym.make(env_name)
    dt = getattr(env.unwrapped, "dt", None)
    env.close()
    return max(1, round(1.0 / dt)) if dt else 30


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description="SAC replay + random episodes -> LeRobot dataset")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--root", required=True)
    p.add_argument("--sac-steps", type=int, default=30_000)
    p.add_argument("--init-random-steps", type=int, default=5_000)
    p.add_argument("--random-episodes", type=int, default=50)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sac = SACConfig(
        total_steps=args.sac_steps,
        init_random_steps=min(args.init_random_steps, args.sac_steps),
        hidden=args.hidden,
        batch_size=args.batch_size,
    )
    res = make_mixed_reward_dataset(
        args.root,
        args.env,
        sac=sac,
        random_episodes=args.random_episodes,
        seed=args.seed,
        overwrite=args.overwrite,
        progress=True,
    )
    summary = {
        "root": str(res.root),
        "sac_episodes": res.num_sac_episodes,
        "random_episodes": res.num_random_episodes,
        "frames": res.num_frames,
        "mean_return": round(res.mean_return, 2),
        "last_10_sac_returns": [round(r, 1) for r in res.sac_returns[-10:]],
        "seconds": round(res.seconds, 1),
    }
    print(json.dumps(summary))  # noqa: T201 (command-line output)
    return 0


if __name__ == "__main__":  # the package imports this module: runpy would warn and run it twice
    raise SystemExit(
        "use `torchrl-goalplan reward-data ...` (`python -m torchrl_goalplan.cli reward-data`)"
    )
