"""A short TorchRL SAC run that records every episode it collects (its replay).

Soft actor-critic (Haarnoja et al. 2018, https://arxiv.org/abs/1801.01290) with TorchRL's
:class:`~torchrl.objectives.SACLoss` (twin critics, learned temperature),
:class:`~torchrl.objectives.SoftUpdate` targets and a TorchRL replay buffer. Its episodes, from the
random warm-up to the last policy, are the "replay" part of
:func:`torchrl_goalplan.data.make_mixed_reward_dataset`.

Example:
    >>> EPISODE_KEYS[:2]  # what every recorded transition keeps
    ('observation', 'action')
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_goalplan.training import progress_bar

__all__ = ["EPISODE_KEYS", "SACConfig", "make_sac_actor", "train_sac"]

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

    Raises:
        ValueError: a count below 1 (``init_random_steps`` below 0).

    Example:
        >>> SACConfig(total_steps=1_000, init_random_steps=100).batch_size
        256
        >>> SACConfig(batch_size=0)
        Traceback (most recent call last):
        ...
        ValueError: batch_size must be >= 1, got 0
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

    Example:
        >>> from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("InvertedPendulum-v5"), DoubleToFloat())
        >>> actor = make_sac_actor(env, hidden=8)
        >>> bool(env.action_spec.is_in(actor(env.reset())["action"]))
        True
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
        >>> from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("InvertedPendulum-v5"), DoubleToFloat())
        >>> _ = env.set_seed(0)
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
