"""GCBC / GCSL: goal-conditioned behaviour cloning on hindsight-relabelled goals.

The baseline every paper of the package compares with (GOPlan's GCSL, MBOLD's and TAP's GCBC):
``min ||pi(s, g) - a||^2`` over dataset transitions whose goal is relabelled to an achieved
goal of a later step of the same episode (uniform future offset, Ghosh et al., 2021, "Learning
to Reach Goals via Iterated Supervised Learning"), with
:class:`~torchrl_goalplan.objectives.GCSLLoss` and
:class:`~torchrl_goalplan.modules.gc_actor.GCActor`. The defaults follow WGCSL's code for
GCSL (Adam, lr 5e-4, 256 x 256 MLP, batch 512) as GOPlan's baselines do.

Examples:
    >>> cfg = GCBCConfig.from_sources(preset="quick")
    >>> cfg.task, cfg.steps
    ('FetchReach-v4', 2000)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn
from torch.autograd.function import once_differentiable
from torchrl.data import LazyTensorStorage

from torchrl_goalplan.data import (
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    OGBenchTrajectoryGoals,
)
from torchrl_goalplan.modules.gc_actor import INITS, GCActor
from torchrl_goalplan.objectives import GCSLLoss
from torchrl_goalplan.recipes.common import adam, recipe_dataset
from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe, TrainConfig
from torchrl_goalplan.recipes.evaluation import EvalSettings

__all__ = ["GCBCConfig", "GCBCRecipe"]


_GELU_K2 = 2.0 * math.sqrt(2.0 / math.pi)  # 2 sqrt(2 / pi)
_GELU_C = 0.044715


class _SigmoidTanhGELU(torch.autograd.Function):
    """``0.5 x (1 + tanh(u)) = x * sigmoid(2 u)``, ``u = sqrt(2/pi) (x + 0.044715 x^3)``.

    The same function as ``gelu(x, approximate="tanh")``, written with ``sigmoid``, which CPUs
    without a fast vectorised ``tanh`` compute several times faster (measured in
    ``docs/benchmarks.md``, "Against the reference implementations"). The backward reuses the
    forward's sigmoid. Results agree with ATen's to float rounding (not bit for bit); first
    derivatives only.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        u = (x * x).mul_(_GELU_K2 * _GELU_C).add_(_GELU_K2).mul_(x)  # 2u
        s = torch.sigmoid_(u)
        ctx.save_for_backward(x, s)
        return x * s

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        x, s = ctx.saved_tensors
        # d/dx [x s(2u)] = s + x s (1 - s) d(2u)/dx, d(2u)/dx = 2 sqrt(2/pi) (1 + 3 c x^2)
        du = (x * x).mul_(3.0 * _GELU_K2 * _GELU_C).add_(_GELU_K2).mul_(x)
        ds = (1.0 - s).mul_(s).mul_(du).add_(s)
        return ds.mul_(grad)


class TanhGELU(nn.GELU):
    """GELU with the tanh approximation: Flax's ``nn.gelu`` default, which OGBench's MLPs use.

    Computed as ``x * sigmoid(2u)`` (:class:`_SigmoidTanhGELU`, the same function, faster than
    ATen's on CPUs without a fast vectorised ``tanh``) for float32 / float64 CPU tensors; ATen's
    ``gelu(approximate="tanh")`` otherwise (other devices, low precision, ``torch.compile``
    traces, where it fuses anyway).

    Examples:
        >>> x = torch.linspace(-6, 6, 101, dtype=torch.float64, requires_grad=True)
        >>> ref = torch.nn.functional.gelu(x, approximate="tanh")
        >>> bool(torch.allclose(TanhGELU()(x), ref, atol=1e-12))
        True
    """

    def __init__(self) -> None:
        super().__init__(approximate="tanh")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        """``gelu(input, approximate="tanh")``, same shape and dtype."""
        if (
            input.device.type == "cpu"
            and input.dtype in (torch.float32, torch.float64)
            and not torch.compiler.is_compiling()
            and not torch.is_autocast_enabled("cpu")
        ):
            return _SigmoidTanhGELU.apply(input)
        return super().forward(input)


#: The actor's hidden activations by config name.
ACTIVATIONS = {"relu": nn.ReLU, "gelu": TanhGELU}


@dataclass
class GCBCConfig(TrainConfig):
    """GCBC on a LeRobot dataset of a goal task, evaluated on fixed test goals."""

    task: str = "FetchReach-v4"
    "Task id of torchrl_goalplan.envs.make_env."
    dataset_root: str = ""
    "LeRobot dataset folder; collected there if missing ('' -> <run_dir>/dataset). A path "
    "ending in .npz is an OGBench dataset file (read, never collected)."
    policy: str = "scripted"
    "Behaviour policy of the collection (torchrl_goalplan.data.make_policy names)."
    policy_kwargs: dict = field(default_factory=dict)
    "Keyword arguments of the behaviour policy (a YAML mapping), e.g. {epsilon: 0.5}."
    num_episodes: int = 200
    "Episodes collected when the dataset does not exist."
    episode_steps: int = 50
    "Steps per collected episode and per test episode."
    collect_envs: int = 1
    "Envs stepped together while collecting."
    cells: tuple[int, ...] = (256, 256)
    "Hidden widths of the actor MLP."
    activation: str = "relu"
    "Hidden activation of the actor: 'relu' (WGCSL's code) or 'gelu' (OGBench's, tanh approx.)."
    squash: bool = True
    "tanh on the actor's output; False: the raw mean, clipped to [-1, 1] when acting (OGBench)."
    init: str = "torch"
    "Weight init of the actor: 'torch' (PyTorch's default) or 'xavier' (OGBench's)."
    final_init_scale: float = 1.0
    "Variance scale of the output layer's Xavier init (OGBench's actors: 0.01)."
    normalize_inputs: bool = True
    "Standardise observations and goals by the dataset's statistics (OGBench feeds them raw)."
    goal_max_offset: int = 0
    "Hindsight goals at most this many steps ahead (0: up to the episode's end); for waypoints."
    goal_rule: str = "future"
    "Hindsight goal: 'future' (uniform over s_t+1..s_T) or 'ogbench' (OGBench's GCDataset rule)."
    batch_size: int = 512
    "Relabelled transitions per update."
    lr: float = 5e-4
    "Adam learning rate."
    num_goals: int = 50
    "Fixed test goals (one episode each)."
    goal_seed: int = 1234
    "Seed of the test goals (held out: not the collection seed)."
    eval_envs: int = 10
    "Envs stepped together during evaluation."

    presets = {
        "quick": {"steps": 2000, "num_episodes": 100, "num_goals": 20, "log_every": 100},
        # OGBench's GCBC (impls/agents/gcbc.py, impls/utils/networks.py): 512 x 3 GELU MLP
        # with no tanh, Xavier init (output layer scale 1e-2), raw inputs, Adam 3e-4, batch
        # 1024, goals uniform over the rest of the trajectory; its protocol: 5 tasks x 50
        # episodes of 1000 steps (docs/ogbench.md). Updates: OGBench runs 1M; this preset 20k
        # (CPU budget).
        "ogbench": {
            "task": "pointmaze-medium-navigate-v0",
            "policy": "ogbench_oracle",
            "num_episodes": 1000,
            "episode_steps": 1000,
            "cells": (512, 512, 512),
            "activation": "gelu",
            "squash": False,
            "init": "xavier",
            "final_init_scale": 0.01,
            "normalize_inputs": False,
            "batch_size": 1024,
            "lr": 3e-4,
            "steps": 20000,
            "num_goals": 250,
            "eval_envs": 50,
            "log_every": 500,
            "checkpoint_every": 2000,
        },
    }

    def validate(self) -> None:
        """Check the fields.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        self.check_task()
        self.check_at_least(
            1, "num_episodes", "episode_steps", "batch_size", "num_goals", "eval_envs"
        )
        if self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if self.goal_max_offset < 0:
            raise ConfigError(f"goal_max_offset must be >= 0, got {self.goal_max_offset}")
        self.check_choices("activation", tuple(ACTIVATIONS))
        self.check_choices("goal_rule", ("future", "ogbench"))
        if self.goal_rule == "ogbench" and self.goal_max_offset:
            raise ConfigError("goal_rule 'ogbench' has no goal_max_offset (use 'future')")
        self.check_choices("init", INITS)
        if self.final_init_scale <= 0:
            raise ConfigError(f"final_init_scale must be > 0, got {self.final_init_scale}")


def _goal_strategy(cfg: GCBCConfig) -> FutureUniformGoals | OGBenchTrajectoryGoals:
    """The hindsight goal strategy of ``cfg.goal_rule``."""
    if cfg.goal_rule == "ogbench":
        return OGBenchTrajectoryGoals()
    return FutureUniformGoals(max_offset=cfg.goal_max_offset or None)


class GCBCRecipe(Recipe):
    """GCBC: a goal-conditioned actor trained by GCSL's hindsight-relabelled regression.

    The actor is :class:`~torchrl_goalplan.modules.gc_actor.GCActor`, the loss
    :class:`~torchrl_goalplan.objectives.GCSLLoss`.

    Args:
        cfg: the config.
    """

    name = "gcbc"
    config_cls = GCBCConfig

    def build(self) -> None:
        """Data, actor, loss and optimiser."""
        cfg = self.cfg
        data = recipe_dataset(self, policy=cfg.policy, policy_kwargs=cfg.policy_kwargs)
        obs_dim, goal_dim = data["observation"].shape[-1], data["achieved_goal"].shape[-1]
        self.actor = GCActor(
            obs_dim,
            goal_dim,
            data["action"].shape[-1],
            num_cells=cfg.cells,
            activation_class=ACTIVATIONS[cfg.activation],
            squash=cfg.squash,
            init=cfg.init,
            final_init_scale=cfg.final_init_scale,
        )
        if cfg.normalize_inputs:
            self.actor.fit_normalization(data["observation"], data["achieved_goal"])
        self.actor = self.actor.to(cfg.device)
        self.loss = GCSLLoss(self.actor).to(cfg.device)
        self.buffer = GoalRelabelReplayBuffer(
            {_goal_strategy(cfg): 1.0},
            storage=LazyTensorStorage(data.shape[0]),
            batch_size=cfg.batch_size,
        )
        # only what a batch is read for: every stored key costs each sample a gather
        stored = ["observation", "achieved_goal", "action", ("next", "achieved_goal")]
        stored.append("episode" if "episode" in data.keys() else ("next", "done"))
        self.buffer.extend(data.select(*stored))
        self.modules = {"actor": self.actor}
        self.optimizers = {"actor": adam(self.loss.actor_network_params.values(True, True), cfg.lr)}

    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One GCSL step on a relabelled batch."""
        batch = self.draw(self.buffer.sample).to(self.cfg.device)
        loss = self.loss(batch)["loss_actor"]
        opt = self.optimizers["actor"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {"loss_actor": loss.detach()}

    # ------------------------------------------------------------------ evaluation
    methods = ("gcbc",)

    def eval_settings(self) -> EvalSettings:
        """One episode per test goal, ``eval_envs`` at a time (OGBench: reached at any step)."""
        cfg = self.cfg
        return EvalSettings(
            steps=cfg.episode_steps, num_envs=cfg.eval_envs, seed=cfg.seed,
            parallel=cfg.env_workers, device=cfg.device,
        )  # fmt: skip

    def make_policy(self, method: str, env: Any) -> Any:
        """The actor (in eval mode an unsquashed actor clamps its actions to the spec)."""
        return self.actor

    def eval_modules(self) -> list[nn.Module]:
        """The actor."""
        return [self.actor]
