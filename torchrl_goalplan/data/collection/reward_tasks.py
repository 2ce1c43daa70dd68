r"""Mixed-quality datasets for gymnasium's MuJoCo reward tasks, in the spirit of D4RL medium-replay.

D4RL cannot be downloaded here, so this module makes a comparable dataset with our own tools:
the **replay of a short TorchRL SAC run** (Haarnoja et al. 2018, https://arxiv.org/abs/1801.01290;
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

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import DoubleToFloat, EnvBase, GymEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_goalplan.data.lerobot_writer import LeRobotWriter

__all__ = [
    "EPISODE_KEYS",
    "MixedDatasetResult",
    "SACConfig",
    "collect_random_episodes",
    "make_mixed_reward_dataset",
    "make_reward_env",
    "make_sac_actor",
    "train_sac",
]

#: The keys every recorded episode keeps (TorchRL layout).
EPISODE_KEYS: tuple = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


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


@dataclass
class SACConfig:
    """Settings of the short SAC run whose replay forms the dataset (SAC paper defaults, smaller).

    Attributes:
        total_steps: environment steps of the run (the replay's size).
        init_random_steps: uniformly random actions before learning starts.
        batch_size: SGD batch size.
        hidden: hidden units of the two-layer actor and critic MLPs.
        lr: Adam learning rate of the actor, critics and temperature.
        gamma: discount.
        tau: polyak rate of the target critics.
        updates_per_step: gradient steps per environment step.
    """

    total_steps: int = 30_000
    init_random_steps: int = 5_000
    batch_size: int = 256
    hidden: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    updates_per_step: int = 1

    def __post_init__(self) -> None:
        """Validates the values."""
        for name in ("total_steps", "batch_size", "hidden", "updates_per_step"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.init_random_steps < 0:
            raise ValueError(f"init_random_steps must be >= 0, got {self.init_random_steps}")


def make_sac_actor(env: EnvBase, hidden: int = 256) -> ProbabilisticActor:
    """Tanh-Gaussian SAC actor for ``env`` (reads ``"observation"``, writes ``"action"``).

    Args:
        env: the env (its action spec bounds the tanh).
        hidden: hidden units of the two-layer MLP.

    Returns:
        a :class:`~torchrl.modules.ProbabilisticActor`.
    """
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[hidden, hidden]),
        NormalParamExtractor(),
    )
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=env.action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": env.action_spec.space.low, "high": env.action_spec.space.high},
        return_log_prob=False,
    )


def _episode_return(episode: TensorDictBase) -> float:
    return float(episode["next", "reward"].sum())


def train_sac(
    env: EnvBase, config: SACConfig | None = None, *, progress: bool = False
) -> tuple[ProbabilisticActor, list[TensorDict]]:
    """Runs a short SAC and records every completed episode (the replay).

    TorchRL's :class:`~torchrl.objectives.SACLoss` (twin critics, learned temperature),
    :class:`~torchrl.objectives.SoftUpdate` targets and a TorchRL replay buffer.

    Args:
        env: a single (unbatched) TorchRL env with ``"observation"``.
        config: the run's settings.

    Keyword Args:
        progress: show a tqdm bar.

    Returns:
        ``(actor, episodes)``: the final actor and the completed episodes in collection order
        (TensorDicts of batch size ``[T]`` with :data:`EPISODE_KEYS`); the unfinished last
        episode is dropped.

    Examples:
        >>> env = make_reward_env("InvertedPendulum-v5", seed=0)
        >>> cfg = SACConfig(total_steps=60, init_random_steps=30, batch_size=16, hidden=16)
        >>> actor, episodes = train_sac(env, cfg)
        >>> sum(ep.batch_size[0] for ep in episodes) <= 60, episodes[0]["next", "done"][-1].item()
        (True, True)
    """
    cfg = config or SACConfig()
    actor = make_sac_actor(env, cfg.hidden)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    qnet = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[cfg.hidden, cfg.hidden]),
        in_keys=["observation", "action"],
    )
    with torch.no_grad():  # initialise lazy shapes
        td0 = env.fake_tensordict()
        actor(td0)
        qnet(td0)
    loss = SACLoss(actor, qnet, num_qvalue_nets=2, loss_function="l2", delay_qvalue=True)
    loss.make_value_estimator(gamma=cfg.gamma)
    updater = SoftUpdate(loss, tau=cfg.tau)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    rb = ReplayBuffer(storage=LazyTensorStorage(cfg.total_steps), batch_size=cfg.batch_size)
    episodes: list[TensorDict] = []
    current: list[TensorDict] = []
    bar = None
    if progress:
        from torchrl_goalplan.training import progress_bar

        bar = progress_bar(total=cfg.total_steps, desc="SAC")
    td = env.reset()
    for step in range(cfg.total_steps):
        if step < cfg.init_random_steps:
            td = env.rand_action(td)
        else:
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                td = actor(td)
        td, next_root = env.step_and_maybe_reset(td)
        transition = td.select(*EPISODE_KEYS).clone()
        current.append(transition)
        rb.add(transition)
        if bool(td["next", "done"]):
            episodes.append(torch.stack(current))
            current = []
            if bar is not None:
                bar.set_postfix(episodes=len(episodes), ret=f"{_episode_return(episodes[-1]):.0f}")
        td = next_root
        if step >= cfg.init_random_steps and len(rb) >= cfg.batch_size:
            for _ in range(cfg.updates_per_step):
                out = loss(rb.sample())
                total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
                optim.zero_grad(set_to_none=True)
                total.backward()
                optim.step()
                updater.step()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return actor, episodes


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
    import gymnasium as gym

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
