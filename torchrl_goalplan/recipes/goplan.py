"""GOPlan: an advantage-weighted CGAN prior, a dynamics ensemble, reanalysis and finetuning.

Wang et al., "GOPlan: Goal-conditioned Offline Reinforcement Learning by Planning with Learned
Models", TMLR 2024 (arXiv 2310.20025), with the GCSL and WGCSL baselines trained on the same
relabelled batches. The run is one schedule of training steps, in three phases:

1. ``pretrain_steps`` pretraining steps on hindsight-relabelled batches (uniform future goals
   with probability 1, at most ``goal_max_offset`` steps ahead when it is set, 0/1 rewards
   at the task threshold, discount 0.98): one
   :class:`~torchrl_goalplan.objectives.dynamics.DynamicsEnsembleLoss` step, then the
   discriminator and the generator of
   :class:`~torchrl_goalplan.objectives.awcgan.AdvantageWeightedCGANLoss` (Eq. 7, with the
   updated discriminator, as the original code), then
   :class:`~torchrl_goalplan.objectives.goal_value.GoalValueLoss`, each with its Adam, and the
   target value network moved every ``target_update_every`` steps;
2. ``bc_steps`` steps of GCSL and WGCSL on the same relabelled batches (WGCSL's advantage from
   the pretrained ``V``); the first of these steps starts GOPlan's policy from the prior;
3. ``finetune_rounds`` rounds of ``finetune_steps`` steps: each round begins with intra- and
   inter-trajectory reanalysis (:class:`~torchrl_goalplan.reanalysis.GOPlanReanalysis`: the
   planner, proposals from the policy being finetuned, imagination truncated where the
   ensemble disagrees by more than ``uncertainty_threshold``) into the reanalysis buffer; the
   steps train ``V``, the discriminator and the finetuned generator on that buffer.

The engine checkpoints every ``checkpoint_every`` steps (the reanalysis buffer included), so a
run resumes mid-phase and mid-round. Evaluation on fixed test goals: ``GCSL``, ``WGCSL``,
``prior`` (the pretrained CGAN, z = 0), ``GOPlan`` (the finetuned CGAN, z = 0) and ``GOPlan2``
(the planner with the finetuned policy as proposal); per method the undiscounted 0/1 return of
the 50-step episodes (the paper's metric) and the final success, with 95% intervals.

Examples:
    >>> cfg = GOPlanConfig.from_sources(preset="quick")
    >>> cfg.impl
    'fused'
    >>> cfg.steps == cfg.pretrain_steps + cfg.bc_steps + cfg.finetune_rounds * cfg.finetune_steps
    True
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.data import (
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ThresholdSuccess,
)
from torchrl_goalplan.envs import get_task, make_env
from torchrl_goalplan.modules.cgan import CGANDiscriminator, CGANGenerator
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.modules.goal_value import GoalValue
from torchrl_goalplan.objectives.awcgan import AdvantageWeightedCGANLoss
from torchrl_goalplan.objectives.dynamics import DynamicsEnsembleLoss
from torchrl_goalplan.objectives.gcsl import GCSLLoss, WGCSLLoss
from torchrl_goalplan.objectives.goal_value import GoalValueLoss
from torchrl_goalplan.planners.goplan import AchievedGoalThresholdReward, GOPlanPlanner
from torchrl_goalplan.reanalysis import GOPlanReanalysis, make_reanalysis_buffer
from torchrl_goalplan.recipes.common import adam as _adam
from torchrl_goalplan.recipes.common import recipe_dataset
from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe, TrainConfig
from torchrl_goalplan.recipes.evaluation import EvalSettings
from torchrl_goalplan.recipes.fused import FusedGOPlanPretrain

__all__ = ["GOPlanConfig", "GOPlanRecipe"]

METHODS = ("GCSL", "WGCSL", "prior", "GOPlan", "GOPlan2")
# the keys a reanalysis transition and a relabelled dataset transition share
_MIX_KEYS = (
    "observation",
    "achieved_goal",
    "action",
    "desired_goal",
    ("next", "observation"),
    ("next", "achieved_goal"),
    ("next", "reward"),
    ("next", "success"),
)


#: The quick preset: small networks and schedule, a few minutes on 2 CPU cores.
_QUICK: dict[str, Any] = {
    "num_episodes": 200,
    "gan_cells": 128,
    "value_cells": 128,
    "dyn_cells": 128,
    "bc_cells": 128,
    "noise_dim": 16,
    "pretrain_steps": 6000,
    "bc_steps": 3000,
    "batch_size": 256,
    "finetune_rounds": 5,
    "num_intra": 100,
    "num_inter": 100,
    "finetune_steps": 400,
    "num_candidates": 10,
    "num_copies": 5,
    "horizon": 10,
    "num_goals": 10,
    "checkpoint_every": 1000,
}


@dataclass
class GOPlanConfig(TrainConfig):
    """GOPlan on a Fetch task; defaults follow GOPlan's code where a CPU allows it."""

    steps: int = 0
    "Set from the schedule: pretrain_steps + bc_steps + finetune_rounds x finetune_steps."
    checkpoint_every: int = 500
    "Steps between checkpoints (and one at the end); a multiple of log_every."
    task: str = "FetchReach-v4"
    "Task id of torchrl_goalplan.envs.make_env (a Fetch task: achieved goal inside the state)."
    dataset_root: str = ""
    "LeRobot dataset folder; collected there if missing ('' -> <run_dir>/dataset). A path "
    "ending in .npz is an OGBench dataset file (read, never collected)."
    policy: Literal["correlated_noise", "uniform", "scripted"] = "correlated_noise"
    "Behaviour policy of the collection."
    noise_std: float | None = None
    "Behaviour noise std (the noisy scripted expert: 0.2); None: the policy's default."
    policy_kwargs: dict = field(default_factory=dict)
    "More behaviour-policy arguments (a YAML mapping), e.g. {epsilon: 0.5}: half random actions."
    num_episodes: int = 400
    "Episodes collected when the dataset does not exist (paper: 2000)."
    episode_steps: int = 50
    "Steps per episode, collected and evaluated (paper: 50)."
    collect_envs: int = 2
    "Envs stepped together while collecting."
    gan_cells: int = 512
    "Hidden width of the generator and the discriminator, 2 layers (GOPlan: 512)."
    value_cells: int = 512
    "Hidden width of V(s, g), 2 layers (GOPlan: 512)."
    dyn_cells: int = 256
    "Hidden width of each dynamics member, 2 layers (GOPlan: 256)."
    dyn_members: int = 5
    "Dynamics ensemble size (GOPlan: 5)."
    rollout_members: Literal["sample", "grouped"] = "sample"
    "Member per rollout row: sample (the code: all computed, one kept) or grouped (1/N cost)."
    noise_dim: int = 64
    "CGAN noise z dimension (GOPlan: 64)."
    bc_cells: int = 256
    "Hidden width of the GCSL / WGCSL actors, 2 layers."
    pretrain_steps: int = 20_000
    "Pretraining steps of dynamics, value, discriminator and generator (paper: 500k)."
    bc_steps: int = 10_000
    "Steps of the GCSL and WGCSL baselines."
    batch_size: int = 512
    "Transitions per step (GOPlan: 512)."
    generator_lr: float = 1e-4
    "Adam lr of the generator."
    discriminator_lr: float = 1e-4
    "Adam lr of the discriminator."
    value_lr: float = 1e-3
    "Adam lr of V(s, g)."
    dynamics_lr: float = 1e-3
    "Adam lr of the dynamics ensemble."
    bc_lr: float = 5e-4
    "Adam lr of the GCSL / WGCSL actors (WGCSL's code: 5e-4)."
    wgcsl_beta: float = 50.0
    "WGCSL advantage scale: our V is in [0, 1], WGCSL's returns ~1 / (1 - gamma) = 50 times larger."
    gamma: float = 0.98
    "Discount of V and of the advantage."
    tau: float = 0.005
    "Polyak rate of the target value network."
    target_update_every: int = 2
    "Steps between target updates."
    beta: float = 60.0
    "Advantage temperature, w = clamp(exp(beta A), 0, M)."
    max_weight: float = 10.0
    "Clip M of the advantage weight."
    fake_weighting: Literal["none", "mean"] = "none"
    "none: Eq. 7 (fake term unweighted); mean: the original code (fake term x batch mean of w)."
    finetune_rounds: int = 10
    "Reanalysis + finetuning rounds (paper: 40)."
    num_intra: int = 200
    "Intra-trajectory reanalyses per round (paper: 1000)."
    num_inter: int = 200
    "Inter-trajectory reanalyses per round (paper: 1000)."
    finetune_steps: int = 500
    "Steps on the reanalysis buffer per round (paper: 1000)."
    finetune_data_fraction: float = 0.0
    "Fraction of each finetuning batch from the relabelled dataset (0: the paper)."
    reanalysis: Literal["both", "intra", "inter"] = "both"
    "Which reanalysis runs: both (paper), intra or inter only."
    reanalysis_actor: Literal["planner", "policy"] = "planner"
    "Who acts in the reanalysis: the planner (paper) or the policy alone (cheaper)."
    reanalysis_capacity: int = 2_000_000
    "Reanalysis buffer size (paper: 2M)."
    reanalysis_horizon: int = 0
    "Most imagined steps per reanalysis, intra offsets and inter horizon (0: episode length)."
    goal_max_offset: int = 0
    "Hindsight goals of the relabelled batches (prior, value, GCSL, WGCSL) at most this many "
    "steps ahead (0: up to the episode's end); for waypoints."
    uncertainty_threshold: float = 0.1
    "Imagination is truncated above this ensemble disagreement (Eq. 4)."
    num_candidates: int = 20
    "Planner: candidate first actions C (paper: 20)."
    num_copies: int = 10
    "Planner: rollouts per candidate (paper: 10)."
    horizon: int = 20
    "Planner: rollout steps K (paper: 20)."
    kappa: float = 2.0
    "Planner: softmax temperature over the candidates' returns."
    num_goals: int = 50
    "Fixed test goals, one episode each (paper: 25 per seed)."
    goal_seed: int = 1000
    "Seed of the test goals (held out: not the collection seed)."
    eval_envs: int = 5
    "Envs stepped together during evaluation."
    eval_deterministic: bool = True
    "CGAN policies act with z = 0 (the original code)."
    methods: tuple[str, ...] = METHODS
    "Evaluated methods: GCSL, WGCSL, prior, GOPlan, GOPlan2."
    impl: Literal["fused", "modules"] = "fused"
    "Pretraining step: fused (plain tensors, 2 backward passes) or modules (the loss modules)."

    renamed = {  # <network>_lr, as every recipe's config
        "lr_generator": "generator_lr",
        "lr_discriminator": "discriminator_lr",
        "lr_value": "value_lr",
        "lr_dynamics": "dynamics_lr",
        "lr_bc": "bc_lr",
    }
    presets = {
        "quick": _QUICK,
        # README command 1: the quick sizes on suboptimal-expert data (half the actions
        # random), where GOPlan's advantage-weighted prior and planner beat GCSL
        "quick-suboptimal": {
            **_QUICK,
            "policy": "scripted",
            "noise_std": 0.2,
            "policy_kwargs": {"epsilon": 0.5},
            "num_goals": 25,
            "methods": ("GCSL", "GOPlan2"),
        },
        # OGBench's navigate tasks (docs/ogbench.md): its datasets (collected beforehand) and
        # protocol (its 5 tasks, 1000-step episodes, success = reached at any step), 10
        # episodes per task instead of 50. Changed from GOPlan's 50-step Fetch tasks: gamma
        # 0.99 (OGBench's value methods), reanalysis capped at 50 imagined steps (GOPlan's
        # episode length; one planner call per step) with the quick preset's planner (10 x 5
        # rollouts of 10 steps, one member per row at 1/5 of the cost), a CPU-sized schedule;
        # GOPlan2 (the planner at test time, every step of 1000 x 50 episodes) is left out.
        "ogbench": {
            "task": "pointmaze-medium-navigate-v0",
            "episode_steps": 1000,
            "gamma": 0.99,
            "wgcsl_beta": 100.0,  # 1 / (1 - gamma), as wgcsl_beta's doc
            "pretrain_steps": 4000,
            "bc_steps": 4000,
            "finetune_rounds": 2,
            "finetune_steps": 500,
            "num_intra": 100,
            "num_inter": 100,
            "reanalysis_horizon": 50,
            "rollout_members": "grouped",
            "num_candidates": 10,
            "num_copies": 5,
            "horizon": 10,
            "num_goals": 50,
            "eval_envs": 50,
            "log_every": 500,
            "checkpoint_every": 1000,
            "methods": ("GCSL", "WGCSL", "prior", "GOPlan"),
        },
        "paper": {
            "num_episodes": 2000,
            "pretrain_steps": 500_000,
            "finetune_rounds": 40,
            "num_intra": 1000,
            "num_inter": 1000,
            "finetune_steps": 1000,
            "num_goals": 25,
            "checkpoint_every": 5000,
        },
    }

    @property
    def phases(self) -> tuple[int, int, int]:
        """Steps where bc starts, where finetuning starts, and the total."""
        bc = self.pretrain_steps
        ft = bc + self.bc_steps
        return bc, ft, ft + self.finetune_rounds * self.finetune_steps

    def validate(self) -> None:
        """Check the fields and set ``steps`` from the schedule.

        Raises:
            ConfigError: naming the field.
        """
        self.steps = self.phases[2]
        super().validate()
        self.check_task()
        self.check_choices("methods", METHODS, allow_empty=True)
        self.check_at_least(
            1, "num_episodes", "episode_steps", "batch_size", "num_goals", "eval_envs"
        )
        self.check_at_least(
            0,
            "pretrain_steps",
            "bc_steps",
            "finetune_rounds",
            "reanalysis_horizon",
            "goal_max_offset",
        )
        if self.finetune_rounds and self.finetune_steps < 1:
            raise ConfigError(f"finetune_steps must be >= 1, got {self.finetune_steps}")
        if not 0.0 <= self.finetune_data_fraction < 1.0:
            raise ConfigError(
                f"finetune_data_fraction must be in [0, 1), got {self.finetune_data_fraction}"
            )
        if self.target_update_every < 1:
            raise ConfigError(f"target_update_every must be >= 1, got {self.target_update_every}")


def achieved_goal_slice(observation: torch.Tensor, achieved_goal: torch.Tensor) -> slice | None:
    """The first ``slice(o, o + G)`` with ``observation[:, o:o + G] == achieved_goal``, or None.

    Examples:
        >>> obs = torch.arange(12.0).reshape(2, 6)
        >>> achieved_goal_slice(obs, obs[:, 3:5])
        slice(3, 5, None)
    """
    g = achieved_goal.shape[-1]
    for o in range(observation.shape[-1] - g + 1):
        if torch.allclose(observation[:, o : o + g], achieved_goal):
            return slice(o, o + g)
    return None


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


class GOPlanRecipe(Recipe):
    """GOPlan's pretraining, baselines, reanalysis + finetuning, and its evaluation.

    Args:
        cfg: the config.
    """

    name = "goplan"
    config_cls = GOPlanConfig

    # ------------------------------------------------------------------ build
    def build(self) -> None:
        """Load (or collect) the dataset, then :meth:`setup`."""
        cfg = self.cfg
        kwargs = dict(cfg.policy_kwargs)
        if cfg.noise_std is not None:
            kwargs["std"] = cfg.noise_std
        data = recipe_dataset(self, policy=cfg.policy, policy_kwargs=kwargs)
        self.setup(data)

    def setup(self, data: TensorDict) -> None:
        """Buffers, networks, losses and optimisers on a loaded dataset.

        Args:
            data: flat transitions of equal-length episodes, with the keys of
                :func:`~torchrl_goalplan.data.load_lerobot_dataset`.

        Raises:
            ValueError: for episodes of unequal length, or an achieved goal that is not a
                slice of the observation.
        """
        cfg = self.cfg
        spec = get_task(cfg.task)
        goal_indices = self._setup_buffer(data, spec.success_threshold)
        # in this order: the networks draw their initial weights in turn (seeded runs repeat)
        self._setup_networks(data)
        self._setup_losses()
        self._setup_optimizers()
        self.reward_fn = AchievedGoalThresholdReward(goal_indices, spec.success_threshold)
        self.reanalysis_buffer = make_reanalysis_buffer(
            cfg.reanalysis_capacity, batch_size=cfg.batch_size
        )
        self._reanalysis = None
        self.fused_pretrain = None
        if cfg.impl == "fused":
            self.fused_pretrain = FusedGOPlanPretrain(self)

    def _setup_buffer(self, data: TensorDict, success_threshold: float) -> slice:
        """The episodes ``[episodes, T]`` and the relabelling buffer of the transitions.

        Returns:
            The slice of the observation that is the achieved goal.

        Raises:
            ValueError: for episodes of unequal length, or an achieved goal that is not a
                slice of the observation.
        """
        lengths = torch.bincount(data["episode"] - data["episode"].min())
        lengths = lengths[lengths > 0]
        if not bool((lengths == lengths[0]).all()):
            raise ValueError("reanalysis needs episodes of equal length; collect a fixed length")
        self.trajectories = data.reshape(-1, int(lengths[0]))  # [episodes, T]
        goal_indices = achieved_goal_slice(data["observation"], data["achieved_goal"])
        if goal_indices is None:
            raise ValueError("GOPlan needs the achieved goal to be a slice of the observation")
        self.rb = GoalRelabelReplayBuffer(
            {FutureUniformGoals(max_offset=self.cfg.goal_max_offset or None): 1.0},
            success_fn=ThresholdSuccess(success_threshold),
            storage=LazyTensorStorage(data.shape[0]),
            batch_size=self.cfg.batch_size,
        )
        self.rb.extend(data)
        return goal_indices

    def _setup_networks(self, data: TensorDict) -> None:
        """The networks, normalised on ``data`` and moved to the device; the fine-tuned copy."""
        cfg = self.cfg
        obs, ag = data["observation"], data["achieved_goal"]
        obs_dim, goal_dim, act_dim = obs.shape[-1], ag.shape[-1], data["action"].shape[-1]
        gan = (cfg.gan_cells,) * 2
        self.generator = CGANGenerator(
            obs_dim, goal_dim, act_dim, noise_dim=cfg.noise_dim, num_cells=gan
        )
        self.discriminator = CGANDiscriminator(obs_dim, goal_dim, act_dim, num_cells=gan)
        self.value = GoalValue(obs_dim, goal_dim, num_cells=(cfg.value_cells,) * 2)
        self.dynamics = DynamicsEnsemble(
            obs_dim,
            act_dim,
            num_members=cfg.dyn_members,
            num_cells=(cfg.dyn_cells,) * 2,
            mode=cfg.rollout_members,
        )
        self.gcsl_actor = GCActor(obs_dim, goal_dim, act_dim, num_cells=(cfg.bc_cells,) * 2)
        self.wgcsl_actor = GCActor(obs_dim, goal_dim, act_dim, num_cells=(cfg.bc_cells,) * 2)
        for net in (self.generator, self.discriminator, self.value, self.gcsl_actor):
            net.fit_normalization(obs, ag)  # goals are achieved goals after relabelling
        self.wgcsl_actor.fit_normalization(obs, ag)
        self.dynamics.fit_normalization(obs, data["next", "observation"])
        # networks first, then the losses: a loss module's .to() moves its functional copies of
        # the parameters but not the wrapped network's buffers (normalisation statistics), which
        # the planner and the reanalysis read through the networks themselves
        for net in (
            self.generator, self.discriminator, self.value, self.dynamics, self.gcsl_actor,
            self.wgcsl_actor,
        ):  # fmt: skip
            net.to(cfg.device)
        self.finetuned = copy.deepcopy(self.generator)  # overwritten when pretraining ends

    def _setup_losses(self) -> None:
        """The loss modules of the networks (on the device) and the value's target updater."""
        cfg = self.cfg
        self.value_loss = GoalValueLoss(self.value, gamma=cfg.gamma)
        self.target_updater = SoftUpdate(self.value_loss, tau=cfg.tau)
        gan_kwargs = dict(
            beta=cfg.beta,
            max_weight=cfg.max_weight,
            gamma=cfg.gamma,
            fake_weighting=cfg.fake_weighting,
        )
        self.prior_loss = AdvantageWeightedCGANLoss(
            self.generator, self.discriminator, self.value, **gan_kwargs
        )
        self.finetune_loss = AdvantageWeightedCGANLoss(
            self.finetuned, self.discriminator, self.value, **gan_kwargs
        )
        self.dynamics_loss = DynamicsEnsembleLoss(self.dynamics)
        self.gcsl_loss = GCSLLoss(self.gcsl_actor)
        self.wgcsl_loss = WGCSLLoss(
            self.wgcsl_actor, self.value, gamma=cfg.gamma, beta=cfg.wgcsl_beta
        )
        for module in (
            self.value_loss, self.prior_loss, self.finetune_loss, self.dynamics_loss,
            self.gcsl_loss, self.wgcsl_loss,
        ):  # fmt: skip
            module.to(cfg.device)

    def _setup_optimizers(self) -> None:
        """One Adam per trained network, and the modules a checkpoint holds."""
        cfg = self.cfg

        def adam(module: torch.nn.Module, lr: float) -> torch.optim.Adam:
            return _adam(module.parameters(), lr)

        self.optimizers = {
            "generator": adam(self.generator, cfg.generator_lr),
            "discriminator": adam(self.discriminator, cfg.discriminator_lr),
            "value": adam(self.value, cfg.value_lr),
            "dynamics": adam(self.dynamics, cfg.dynamics_lr),
            "gcsl": adam(self.gcsl_actor, cfg.bc_lr),
            "wgcsl": adam(self.wgcsl_actor, cfg.bc_lr),
            "finetuned": adam(self.finetuned, cfg.generator_lr),
        }
        self.modules = {
            "generator": self.generator,
            "finetuned": self.finetuned,
            "discriminator": self.discriminator,
            "dynamics": self.dynamics,
            "gcsl": self.gcsl_actor,
            "wgcsl_loss": self.wgcsl_loss,  # the WGCSL actor and its filter schedule
            "value_loss": self.value_loss,  # V and its target network
        }

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Modules, optimisers and the reanalysis buffer's transitions."""
        state = super().state_dict()
        n = len(self.reanalysis_buffer)
        state["reanalysis"] = self.reanalysis_buffer[:n].clone() if n else None
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (the reanalysis buffer is refilled)."""
        super().load_state_dict(state)
        self.reanalysis_buffer.empty()
        if state.get("reanalysis") is not None:
            self.reanalysis_buffer.extend(state["reanalysis"])

    # ------------------------------------------------------------------ update
    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One step of the phase ``step`` falls in (pretraining, baselines or finetuning)."""
        bc_start, ft_start, _ = self.cfg.phases
        if step < bc_start:
            return self._pretrain_step(step)
        if step < ft_start:
            if step == bc_start:  # GOPlan's policy starts from the prior (and its Adam state)
                self.finetuned.load_state_dict(self.generator.state_dict())
                self.optimizers["finetuned"].load_state_dict(
                    self.optimizers["generator"].state_dict()
                )
            return self._bc_step()
        local = step - ft_start
        metrics: dict[str, torch.Tensor] = {}
        if step == ft_start and bc_start == ft_start:  # no baselines: start from the prior here
            self.finetuned.load_state_dict(self.generator.state_dict())
            self.optimizers["finetuned"].load_state_dict(self.optimizers["generator"].state_dict())
        if local % self.cfg.finetune_steps == 0:
            metrics.update(self._reanalyse())
        metrics.update(self._finetune_step(local % self.cfg.finetune_steps))
        return metrics

    def _pretrain_step(self, step: int, batch: TensorDictBase | None = None) -> dict:
        """One pretraining step (``batch``: a relabelled batch, sampled if ``None``)."""
        opts = self.optimizers
        for m in (self.generator, self.discriminator, self.value, self.dynamics):
            m.train()
        if batch is None:
            batch = self.draw(self.rb.sample).to(self.cfg.device)
        if self.fused_pretrain is not None:
            return self.fused_pretrain(step, batch)
        dyn = self.dynamics_loss(batch)
        _step(opts["dynamics"], dyn["loss_dynamics"])
        loss_d, info_d = self.prior_loss.discriminator_loss(batch)
        _step(opts["discriminator"], loss_d)
        loss_g, _ = self.prior_loss.generator_loss(batch)  # with the updated D, as the code
        _step(opts["generator"], loss_g)
        val = self.value_loss(batch)
        _step(opts["value"], val["loss_value"])
        if step % self.cfg.target_update_every == 0:
            self.target_updater.step()
        return {
            "pretrain/loss_dynamics": dyn["loss_dynamics"].detach(),
            "pretrain/loss_discriminator": loss_d.detach(),
            "pretrain/loss_generator": loss_g.detach(),
            "pretrain/loss_value": val["loss_value"].detach(),
            "pretrain/value": val["value"].detach().mean(),
            "pretrain/weight": info_d["weight"].detach().mean(),
            "pretrain/relabelled_reward": batch.get(("next", "reward")).float().mean(),
        }

    def _bc_step(self) -> dict[str, torch.Tensor]:
        self.gcsl_actor.train()
        self.wgcsl_loss.train()
        self.value.eval()  # WGCSL's advantage comes from the pretrained V
        batch = self.draw(self.rb.sample).to(self.cfg.device)  # the same batch for both baselines
        gcsl = self.gcsl_loss(batch)
        _step(self.optimizers["gcsl"], gcsl["loss_actor"])
        wgcsl = self.wgcsl_loss(batch)
        _step(self.optimizers["wgcsl"], wgcsl["loss_actor"])
        return {
            "bc/loss_gcsl": gcsl["loss_actor"].detach(),
            "bc/loss_wgcsl": wgcsl["loss_actor"].detach(),
            "bc/wgcsl_weight": torch.as_tensor(wgcsl["weight"]).detach().float().mean(),
        }

    def make_planner(self, policy: torch.nn.Module) -> Any:
        """GOPlan's planner: ``policy`` proposals rolled through the dynamics ensemble."""
        cfg = self.cfg
        probe = make_env(cfg.task)
        action_spec = probe.action_spec
        probe.close()
        return GOPlanPlanner(
            policy,
            self.dynamics,
            self.reward_fn,
            action_spec=action_spec,
            num_candidates=cfg.num_candidates,
            num_copies=cfg.num_copies,
            horizon=cfg.horizon,
            kappa=cfg.kappa,
        )

    def _reanalyse(self) -> dict[str, torch.Tensor]:

        cfg = self.cfg
        if self._reanalysis is None:
            actor = self.make_planner(self.finetuned)
            self._reanalysis = GOPlanReanalysis(
                actor if cfg.reanalysis_actor == "planner" else self.finetuned,
                self.dynamics,
                self.reward_fn,
                uncertainty_fn=self.dynamics.disagreement,  # Eq. 4 on standardised states
                uncertainty_threshold=cfg.uncertainty_threshold,
                inter_horizon=cfg.reanalysis_horizon or None,
                intra_max_offset=cfg.reanalysis_horizon or None,
                buffer=self.reanalysis_buffer,
            )
        self.finetuned.eval()  # evaluation statistics while planning
        self.finetuned.deterministic = False
        self.dynamics.eval()
        with torch.no_grad():
            counts = self._reanalysis.reanalyse(
                self.trajectories,
                cfg.num_intra if cfg.reanalysis in ("both", "intra") else 0,
                cfg.num_inter if cfg.reanalysis in ("both", "inter") else 0,
            )
        out = {f"reanalysis/{k}": torch.tensor(float(v)) for k, v in counts.items()}
        out["reanalysis/buffer_size"] = torch.tensor(float(len(self.reanalysis_buffer)))
        return out

    def _finetune_batch(self) -> TensorDictBase:
        """A reanalysis batch (no relabelling, the authors' her_prob = 0), optionally mixed."""
        cfg = self.cfg
        n_data = round(cfg.batch_size * cfg.finetune_data_fraction)
        if n_data == 0:
            return self.draw(self.reanalysis_buffer.sample).to(cfg.device)
        re = self.draw(lambda: self.reanalysis_buffer.sample(batch_size=cfg.batch_size - n_data))
        ds = self.draw(lambda: self.rb.sample(batch_size=n_data))
        re, ds = re.select(*_MIX_KEYS), ds.select(*_MIX_KEYS)
        for key in (("next", "success"), ("next", "reward")):
            ds[key] = ds[key].to(re[key].dtype)
        return torch.cat([re, ds], 0).to(cfg.device)

    def _finetune_step(self, k: int) -> dict[str, torch.Tensor]:
        opts = self.optimizers
        self.finetuned.train()
        batch = self._finetune_batch()
        val = self.value_loss(batch)
        _step(opts["value"], val["loss_value"])
        loss_d, info_d = self.finetune_loss.discriminator_loss(batch)
        _step(opts["discriminator"], loss_d)
        loss_g, _ = self.finetune_loss.generator_loss(batch)
        _step(opts["finetuned"], loss_g)
        if k % self.cfg.target_update_every == 0:
            self.target_updater.step()
        return {
            "finetune/loss_value": val["loss_value"].detach(),
            "finetune/loss_discriminator": loss_d.detach(),
            "finetune/loss_generator": loss_g.detach(),
            "finetune/weight": info_d["weight"].detach().mean(),
        }

    # ------------------------------------------------------------------ evaluation
    def eval_settings(self) -> EvalSettings:
        """One episode of ``episode_steps`` per test goal, ``eval_envs`` at a time."""
        cfg = self.cfg
        return EvalSettings(
            steps=cfg.episode_steps, num_envs=cfg.eval_envs, seed=cfg.seed,
            parallel=cfg.env_workers,
        )  # fmt: skip

    def make_policy(self, method: str, env: Any) -> Any:
        """The policy of one method.

        ``GCSL`` / ``WGCSL``: the baselines' actors; ``GOPlan2``: the planner over the finetuned
        prior's stochastic proposals; ``prior`` / ``GOPlan``: the pretrained / finetuned prior
        alone (deterministic with ``eval_deterministic``).
        """
        if method == "GCSL":
            return self.gcsl_actor
        if method == "WGCSL":
            return self.wgcsl_actor
        if method == "GOPlan2":
            self.finetuned.deterministic = False  # stochastic proposals for the planner
            return self.make_planner(self.finetuned)
        policy = self.generator if method == "prior" else self.finetuned
        policy.deterministic = self.cfg.eval_deterministic
        return policy

    def eval_modules(self) -> list[torch.nn.Module]:
        """The priors, the ensemble and the baselines' actors."""
        return [self.generator, self.finetuned, self.dynamics, self.gcsl_actor, self.wgcsl_actor]

    def evaluate(self) -> list[dict[str, Any]] | None:
        """Every method on the run's test goals; the priors are stochastic again after."""
        try:
            return super().evaluate()
        finally:
            self.finetuned.deterministic = False
            self.generator.deterministic = False
