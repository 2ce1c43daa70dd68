"""MBOLD from 64x64 images: a conv CQL-TD3 distance, a conv frame predictor, CEM on frames.

Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances", ICLR 2021
(arXiv 2012.15373), in its image setting (table 1), on a Meta-World task rendered at
``image_size`` (64) pixels.

Data: a random correlated-noise LeRobot dataset with renders (``pixels``) and goal renders
(``goal_pixels``), collected once (:func:`~torchrl_goalplan.recipes.common.recipe_dataset`).
One training step is one distance update and one predictor update, through the loss modules:

* the distance: :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (TD3 with twin critics,
  rewards ``(1, 10)``, gamma 0.8, Lagrangian CQL over ``cql_actions`` uniform actions with tau
  3.0, ``SoftUpdate(eps=0.995)``) with MBOLD's conv networks,
  :class:`~torchrl_goalplan.modules.GCImageQValue` (encoder [8, 16, 32, 64] on the stacked
  6-channel image pair, 6 x 128 head) and :class:`~torchrl_goalplan.modules.GCImageActor`
  (10 x 128), on batches of a :class:`~torchrl_goalplan.data.GoalRelabelReplayBuffer`: goal
  frames 50% geometric future (p = 0.3), 50% proprio nearest-neighbour negatives, the goal
  indicator an exact match of the next frame with the goal frame (MBOLD's ``1[s_{t+1} = g]``);
* the predictor: the deterministic action-conditioned
  :class:`~torchrl_goalplan.modules.image_predictor.ConvActionConditionedPredictor` with
  :class:`~torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss` (Eq. 1, errors in
  units of 255) on ``[B, h + 1]`` frame windows of TorchRL's ``SliceSampler``.

Evaluation (``methods``) on fixed test goals rendered as goal images (the simulator state of the
goal is stored with it): ``cem_distance`` (CEM through the frame predictor, scored by the
learned distance of the last predicted frame to the goal image, MBOLD's Eq. 3),
``cem_pixel_mse`` (the same CEM scored by the pixel MSE, Visual Foresight), ``actor`` (the conv
actor alone), ``q_shooting`` (argmax of ``min_i Q_i`` over ``shooting_actions`` uniform actions
per step, appendix C.3, with the conv critics), ``gcbc`` (goal-conditioned behaviour cloning
from pixels: the paper's conv actor regressing the dataset action on future-uniform goal
frames, trained beside the distance when evaluated) and ``random`` (chance level).

Deviations from the paper (``docs/mbold.md`` has the measurements): the frame predictor is a
deterministic conv encoder-decoder with a conv GRU and mask compositing, not SAVP (with
``predictor="latent"``, :class:`~torchrl_goalplan.modules.ConvLatentActionPredictor`, rolled
out in its recurrent state from the first frame rather than on its own frames); the conv
encoder pads its convolutions (64 -> 32 -> 16 -> 8 -> 4) and the actor counts its output layer
among its 10 (see :mod:`torchrl_goalplan.modules.gc_networks`); CEM warm-starts each replan
from the shifted previous plan; the default budget (2,000 episodes, 20k steps) is below MBOLD's
10,000 episodes and 300 epochs (the ``paper`` preset has those sizes: GPU work). The test goals
are the state recipe's (:func:`~torchrl_goalplan.recipes.mbold.mbold_goal_kind`: on object
tasks such as push-v3, only goals that zero actions do not reach); the evaluation runs on the
CPU (on copies of the networks when they train on another device).

Examples:
    >>> cfg = MBOLDImagesConfig.from_sources(preset="quick")
    >>> cfg.task, cfg.steps, cfg.image_size, cfg.methods
    ('reach-v3', 20, 64, ('cem_distance', 'cem_pixel_mse', 'actor'))
    >>> MBOLDImagesRecipe.name
    'mbold-images'
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.data import ExactMatchSuccess, FutureUniformGoals, GoalRelabelReplayBuffer
from torchrl_goalplan.envs import get_task
from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.modules import (
    GCConvEncoder,
    GCImageActor,
    GCImageQValue,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.modules.image_predictor import (
    COMPOSITES,
    ConvActionConditionedPredictor,
    ConvLatentActionPredictor,
)
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.planners import (
    CallableCost,
    LastStateMSECost,
    QShootingPolicy,
    actor_policy,
    random_policy,
)
from torchrl_goalplan.recipes.common import adam, recipe_dataset
from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe
from torchrl_goalplan.recipes.evaluation import EvalSettings, eval_mode, run_test_goals
from torchrl_goalplan.recipes.mbold.config import CEMConfig, MBOLDBaseConfig
from torchrl_goalplan.recipes.mbold.goals import achieved_slice, goal_strategies, mbold_goal_kind
from torchrl_goalplan.recipes.mbold.plots import save_heatmaps
from torchrl_goalplan.recipes.mbold.policies import make_cem_planner
from torchrl_goalplan.recipes.mbold.updates import distance_update, prediction_update

__all__ = ["ImageQShootingPolicy", "MBOLDImagesConfig", "MBOLDImagesRecipe"]

METHODS = ("cem_distance", "cem_pixel_mse", "actor", "q_shooting", "gcbc", "random")
#: The frame predictors: ``ConvActionConditionedPredictor`` and ``ConvLatentActionPredictor``.
PREDICTORS = ("frame", "latent")
#: The image keys of the envs and of the dataset.
PIXELS, GOAL_PIXELS = "pixels", "goal_pixels"


class ImageQShootingPolicy(QShootingPolicy):
    """:class:`~torchrl_goalplan.planners.QShootingPolicy` on image observations.

    At every step: ``argmax_a min_i Q_i(pixels, a, goal_pixels)`` over ``num_actions`` uniform
    actions, one batched critic call: the image critic encodes each of the ``B`` image pairs
    once and scores its ``num_actions`` actions on the cached features.

    Args:
        loss: the trained :class:`~torchrl_goalplan.objectives.GCDistanceLoss` with image
            critics (in eval mode: they have batch-norm).
        action_spec: the env's action spec (bounds of the uniform actions).
        num_actions: candidates per step.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from torchrl_goalplan.modules import (
        ...     GCImageActor, GCImageQValue, make_gc_actor, make_gc_qvalue)
        >>> from torchrl_goalplan.objectives import GCDistanceLoss
        >>> loss = GCDistanceLoss(make_gc_actor(GCImageActor(4, num_layers=2, width=8)),
        ...                       make_gc_qvalue(GCImageQValue(4, num_layers=2, width=8))).eval()
        >>> policy = ImageQShootingPolicy(loss, Bounded(-1, 1, shape=(2, 4)), num_actions=5)
        >>> img = torch.zeros(2, 64, 64, 3, dtype=torch.uint8)
        >>> td = TensorDict(pixels=img, goal_pixels=img, batch_size=[2])
        >>> policy(td)["action"].shape
        torch.Size([2, 4])
    """

    keys = (PIXELS, GOAL_PIXELS)


@dataclass
class MBOLDImagesConfig(CEMConfig, MBOLDBaseConfig):
    """MBOLD on 64x64 Meta-World renders; defaults are MBOLD's where it has one."""

    task: str = "reach-v3"
    "Task id of torchrl_goalplan.envs.make_env (a Meta-World task)."
    dataset_root: str = ""
    "LeRobot dataset folder with renders; collected there if missing ('' -> <run_dir>/dataset)."
    episode_steps: int = 30
    "Steps per collected episode (MBOLD: 30); the last frame of each is dropped on loading."
    image_size: int = 64
    "Side of the renders (MBOLD: 64); a multiple of 2**len(predictor_filters)."
    q_layers: int = 6
    "Linear layers of the Q head, output included (MBOLD A.1: 6 x 128); at least 2."
    actor_layers: int = 10
    "Linear layers of the actor, output included (MBOLD A.1: 10 x 128)."
    head_width: int = 128
    "Width of the Q and actor heads (MBOLD: 128)."
    distance_batch_size: int = 32
    "Relabelled transitions per distance update (MBOLD: 32-64)."
    cql_actions: int = 10
    "Uniform actions per state in the CQL penalty (MBOLD's code: 10)."
    vmap_critics: bool = True
    "Twin critics in one vmap call (TorchRL's default); False calls them in turn (faster on CPU)."
    predictor: str = "frame"
    "Frame predictor: 'frame' (fed its own frames, SAVP-like) or 'latent' (decodes what is read)."
    predictor_filters: tuple[int, ...] = (32, 64, 128)
    "Encoder widths of the frame predictor (one stride-2 conv each)."
    predictor_batch_size: int = 16
    "Windows of cem_horizon + 1 frames per predictor update."
    predictor_bottleneck_norm: bool = True
    "Layer-normalise the predictor's bottleneck before adding the action (False: the former model)."
    predictor_composite: str = "mask"
    "Next frame of the predictor: 'mask' (SAVP's compositing) or 'residual' (frame + delta)."
    predictor_updates: int = 1
    "Predictor updates per training step (each on fresh windows)."
    predictor_change_weight: float = 0.0
    "Extra weight of the pixels that changed since a window's first frame (0: MBOLD's Eq. 1)."
    methods: tuple[str, ...] = ("cem_distance", "cem_pixel_mse", "actor")
    "Evaluated methods: cem_distance, cem_pixel_mse, actor, q_shooting, gcbc, random."
    heatmap: bool = True
    "Write the learned image distance over hand / object positions around test goal 0."
    heatmap_grid: int = 15
    "Points per side of the heatmap's x-y grid (one render each)."

    presets = {
        "quick": {  # the former train_images.py --tiny: every stage at toy size
            "num_episodes": 10,
            "steps": 20,
            "checkpoint_every": 10,
            "log_every": 10,
            "num_goals": 2,
            "eval_envs": 2,
            "eval_steps": 6,
            "q_layers": 2,
            "actor_layers": 2,
            "predictor_filters": (8, 16, 32),
            "distance_batch_size": 8,
            "predictor_batch_size": 2,
            "cem_candidates": 20,
            "cem_elites": 4,
            "cem_iterations": 2,
        },
        # one seed of training and evaluation in about 90 min on 2 CPU cores; sized with
        # benchmarks/bench_mbold_images.py (docs/mbold.md, "A reduced scale for a CPU")
        "cpu": {
            # 500 rendered episodes collect in about 8 min (2,000 took 49 min, more than half
            # of the budget); the results table in docs/mbold.md ran on 500 per seed
            "num_episodes": 500,
            "steps": 3000,
            "checkpoint_every": 500,
            "log_every": 100,
            "image_size": 48,
            "predictor": "latent",
            "predictor_filters": (16, 32, 64),
            # the mask saturates to a copy of the frame within 100 updates; a residual frame
            # with the moving pixels weighted 21x (a few % of a 48-px render, so about half of
            # the loss) learns the hand (docs/mbold.md, measured on the training windows)
            "predictor_composite": "residual",
            "predictor_change_weight": 20.0,
            "predictor_batch_size": 8,
            "vmap_critics": False,
            "num_goals": 50,
            "eval_envs": 10,
            "cem_candidates": 100,
            "methods": ("cem_distance", "cem_pixel_mse", "actor", "q_shooting", "gcbc"),
        },
        "paper": {
            "num_episodes": 10000,
            "steps": 200_000,
            "checkpoint_every": 5000,
            "num_goals": 100,
        },
    }

    def validate(self) -> None:
        """Check the fields.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        self.check_task("metaworld")
        self.check_choices("methods", METHODS, allow_empty=True)
        self.check_choices("predictor", PREDICTORS)
        self.check_choices("predictor_composite", COMPOSITES)
        self.check_at_least(
            1,
            "num_episodes",
            "collect_envs",
            "actor_layers",
            "head_width",
            "distance_batch_size",
            "cql_actions",
            "policy_delay",
            "predictor_batch_size",
            "predictor_updates",
            "num_goals",
            "eval_envs",
            "eval_steps",
            "cem_iterations",
            "cem_horizon",
            "shooting_actions",
            "heatmap_grid",
        )
        if self.predictor_change_weight < 0:
            raise ConfigError(
                f"predictor_change_weight must be >= 0, got {self.predictor_change_weight}"
            )
        if self.heatmap_half_width <= 0:
            raise ConfigError(f"heatmap_half_width must be > 0, got {self.heatmap_half_width}")
        self.check_at_least(2, "q_layers")  # the action enters the head's second layer
        if not self.predictor_filters or min(self.predictor_filters) < 1:
            raise ConfigError(f"predictor_filters must be positive, got {self.predictor_filters}")
        div = 2 ** len(self.predictor_filters)
        if self.image_size < 16 or self.image_size % div:
            raise ConfigError(
                f"image_size must be >= 16 and a multiple of 2**len(predictor_filters) = {div}, "
                f"got {self.image_size}"
            )
        for name in ("distance_lr", "alpha_lr", "predictor_lr"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.gamma < 0.9:
            raise ConfigError(
                f"gamma must be in (0, 0.9) for the (1, 10) rewards to encode distances, "
                f"got {self.gamma}"
            )
        if not 0.0 <= self.negative_fraction <= 1.0:
            raise ConfigError(f"negative_fraction must be in [0, 1], got {self.negative_fraction}")
        if not 0.0 < self.geometric_p < 1.0:
            raise ConfigError(f"geometric_p must be in (0, 1), got {self.geometric_p}")
        if not 0.0 <= self.polyak < 1.0:
            raise ConfigError(f"polyak must be in [0, 1), got {self.polyak}")
        if self.cem_horizon + 2 > self.episode_steps:
            raise ConfigError(
                f"cem_horizon + 2 = {self.cem_horizon + 2} does not fit in "
                f"{self.episode_steps}-step episodes (episode_steps): a window holds "
                "cem_horizon + 1 frames and the last frame of each episode is dropped"
            )
        if not 2 <= self.cem_elites <= self.cem_candidates:
            raise ConfigError(
                f"cem_elites must be in [2, cem_candidates = {self.cem_candidates}], "
                f"got {self.cem_elites}"
            )
        if not 1 <= self.cem_replan_every <= self.cem_horizon:
            raise ConfigError(
                f"cem_replan_every must be in [1, cem_horizon = {self.cem_horizon}], "
                f"got {self.cem_replan_every}"
            )


class MBOLDImagesRecipe(Recipe):
    """MBOLD's image distance and frame predictor training, and the planners it evaluates.

    Args:
        cfg: the config.
    """

    name = "mbold-images"
    config_cls = MBOLDImagesConfig

    # ------------------------------------------------------------------ build
    _cpu_copies: tuple[nn.Module, nn.Module, nn.Module | None] | None = None

    def build(self) -> None:
        """Data (collected with renders if missing), buffers, networks, losses, optimisers."""
        cfg = self.cfg
        data = recipe_dataset(
            self, policy="correlated_noise", from_pixels=True, image_size=cfg.image_size
        )
        self.setup(data)

    def setup(self, data: TensorDict) -> None:
        """Buffers, networks, losses and optimisers on a loaded dataset.

        Args:
            data: flat transitions with the keys of
                :func:`~torchrl_goalplan.data.load_lerobot_dataset` for an image dataset
                (``pixels``, ``goal_pixels``, ``achieved_goal``, ``proprio``, ``action``,
                ``episode`` and ``("next", ...)``, ``("next", "pixels")`` included).

        Raises:
            ValueError: if the dataset has no renders of ``image_size``.
        """
        size = self.cfg.image_size
        if PIXELS not in data.keys() or tuple(data[PIXELS].shape[1:]) != (size, size, 3):
            got = tuple(data[PIXELS].shape[1:]) if PIXELS in data.keys() else "no pixels"
            raise ValueError(
                f"the dataset needs ({size}, {size}, 3) renders under 'pixels', got {got}"
            )
        self._build_buffers(data)
        self._build_models()

    def _build_buffers(self, data: TensorDict) -> None:
        cfg, n = self.cfg, data.shape[0]
        self.distance_rb = GoalRelabelReplayBuffer(
            goal_strategies(cfg.geometric_p, cfg.negative_fraction),
            goal_keys={"desired_goal": "achieved_goal", GOAL_PIXELS: PIXELS},
            success_fn=ExactMatchSuccess(achieved_key=("next", PIXELS), goal_key=GOAL_PIXELS),
            terminate_on_success=True,
            storage=LazyTensorStorage(n),
            batch_size=cfg.distance_batch_size,
        )
        self.distance_rb.extend(data)
        window = cfg.cem_horizon + 1
        self.predictor_rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(n),
            sampler=SliceSampler(slice_len=window, traj_key="episode", strict_length=True),
            batch_size=cfg.predictor_batch_size * window,
        )
        self.predictor_rb.extend(data.select(PIXELS, "action", "episode"))
        self.pairs_rb = None
        if "gcbc" in cfg.methods:  # GCBC's hindsight pairs: goal frames uniform in the future
            self.pairs_rb = GoalRelabelReplayBuffer(
                {FutureUniformGoals(): 1.0},
                goal_keys={"desired_goal": "achieved_goal", GOAL_PIXELS: PIXELS},
                storage=LazyTensorStorage(n),
                batch_size=cfg.distance_batch_size,
            )
            keys = (PIXELS, "achieved_goal")
            next_keys = [("next", k) for k in keys]
            self.pairs_rb.extend(data.select(*keys, *next_keys, "action", "episode"))

    def _build_models(self) -> None:
        cfg = self.cfg
        act_dim = get_task(cfg.task).action_dim
        actor = GCImageActor(
            act_dim,
            encoder=GCConvEncoder(cfg.image_size),
            num_layers=cfg.actor_layers,
            width=cfg.head_width,
        )
        qvalue = GCImageQValue(
            act_dim,
            encoder=GCConvEncoder(cfg.image_size),
            num_layers=cfg.q_layers,
            width=cfg.head_width,
        )
        # networks before losses: a loss's .to() leaves the network's own buffers behind
        actor, qvalue = actor.to(cfg.device), qvalue.to(cfg.device)
        self.distance_loss = GCDistanceLoss(
            make_gc_actor(actor),
            make_gc_qvalue(qvalue),
            gamma=cfg.gamma,
            cql_tau=cfg.cql_tau,
            num_random_actions=cfg.cql_actions,
            deactivate_vmap=not cfg.vmap_critics,
        ).to(cfg.device)
        self.updater = SoftUpdate(self.distance_loss, eps=cfg.polyak)
        predictor_cls = {
            "frame": ConvActionConditionedPredictor,
            "latent": ConvLatentActionPredictor,
        }[cfg.predictor]
        self.predictor = predictor_cls(
            act_dim,
            image_size=cfg.image_size,
            filters=cfg.predictor_filters,
            bottleneck_norm=cfg.predictor_bottleneck_norm,
            composite=cfg.predictor_composite,
        ).to(cfg.device)
        self.prediction_loss = MultiStepPredictionLoss(
            self.predictor,
            horizon=cfg.cem_horizon,
            error_scale=torch.tensor(255.0),
            change_weight=cfg.predictor_change_weight,
        ).to(cfg.device)
        self.prediction_loss.set_keys(observation=PIXELS)
        dl = self.distance_loss
        self.optimizers = {
            "critic": adam(dl.qvalue_network_params.values(True, True), cfg.distance_lr),
            "actor": adam(dl.actor_network_params.values(True, True), cfg.distance_lr),
            "alpha": adam([dl.log_alpha], cfg.alpha_lr),
            "predictor": adam(self.predictor.parameters(), cfg.predictor_lr),
        }
        self.modules = {"distance_loss": dl, "predictor": self.predictor}
        self.gcbc_loss = None
        if self.pairs_rb is not None:
            net = GCImageActor(
                act_dim,
                encoder=GCConvEncoder(cfg.image_size),
                num_layers=cfg.actor_layers,
                width=cfg.head_width,
            ).to(cfg.device)
            self.gcbc_loss = GCSLLoss(make_gc_actor(net), goal_key=GOAL_PIXELS).to(cfg.device)
            params = self.gcbc_loss.actor_network_params.values(True, True)
            self.optimizers["gcbc"] = adam(params, cfg.distance_lr)
            self.modules["gcbc_loss"] = self.gcbc_loss
            self.gcbc_loss.train()
        self.distance_loss.train()
        self.predictor.train()

    # ------------------------------------------------------------------ update
    def sample(self) -> tuple[TensorDictBase, TensorDictBase]:
        """A relabelled distance batch and ``[B, h + 1]`` frame windows, on the device."""
        device = self.cfg.device
        batch = self.draw(self.distance_rb.sample).to(device)
        return batch, self.sample_windows()

    def sample_windows(self) -> TensorDictBase:
        """``[B, h + 1]`` frame windows of :attr:`predictor_rb`, on the device."""
        h = self.cfg.cem_horizon
        return self.draw(lambda: self.predictor_rb.sample().reshape(-1, h + 1)).to(self.cfg.device)

    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One distance update and ``predictor_updates`` predictor updates.

        At each logged step the predictor's :meth:`action sensitivity
        <torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss.action_sensitivity>`
        on the step's windows is logged too (``action_effect_last``, ``true_change_last``, in
        grey levels): a predictor that ignores its actions shows an effect near 0.
        """
        batch, windows = self.sample()
        metrics = self.update_distance(step, batch)
        predictor = [self.update_predictor(windows)]
        predictor += [
            self.update_predictor(self.sample_windows())
            for _ in range(self.cfg.predictor_updates - 1)
        ]  # the logged predictor metrics are the step's means
        metrics.update({k: torch.stack([m[k] for m in predictor]).mean() for k in predictor[0]})
        if (step + 1) % self.cfg.log_every == 0 and windows.shape[0] >= 2:
            metrics.update(self.prediction_loss.action_sensitivity(windows))
        if self.gcbc_loss is not None:
            pairs = self.draw(self.pairs_rb.sample).to(self.cfg.device)
            loss = self.gcbc_loss(pairs)["loss_actor"]
            opt = self.optimizers["gcbc"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            metrics["loss_gcbc"] = loss.detach()
        metrics["success_fraction"] = batch.get(("next", "success")).float().mean()
        return metrics

    def update_distance(self, step: int, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """One CQL-TD3 step of the conv critics, actor and log-alpha, then the target update.

        The four losses of :class:`~torchrl_goalplan.objectives.GCDistanceLoss` are summed and
        differentiated once (the actor's every ``policy_delay`` steps), each optimiser steps,
        then :class:`~torchrl.objectives.SoftUpdate` moves the targets.

        Args:
            step: the 0-based step (for ``policy_delay``).
            batch: a relabelled batch of :attr:`distance_rb`, on the device.

        Returns:
            The losses, the CQL penalty, alpha and the mean Q of the data actions (detached).
        """
        update_actor = step % self.cfg.policy_delay == 0
        return distance_update(
            self.distance_loss, self.updater, self.optimizers, batch, update_actor=update_actor
        )

    def update_predictor(self, windows: TensorDictBase) -> dict[str, torch.Tensor]:
        """One Eq. 1 step of the frame predictor on ``[B, h + 1]`` windows.

        Args:
            windows: frame windows of :attr:`predictor_rb`, on the device.

        Returns:
            ``loss_prediction`` and ``prediction_error_last`` (the error of step ``h``).
        """
        return prediction_update(self.prediction_loss, self.optimizers["predictor"], windows)

    # ------------------------------------------------------------------ evaluation
    def test_goals(self) -> TensorDict:
        """The run's test goals (generated once, saved in the run folder).

        Each goal holds the simulator state it was taken from (``goal_qpos`` /
        ``goal_qvel``), from which the evaluation envs render its goal image. They are the
        state recipe's (:func:`~torchrl_goalplan.recipes.mbold.mbold_goal_kind`): on object
        tasks, only goals that zero actions do not reach.
        """
        cfg = self.cfg
        return run_test_goals(
            self.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed, kind=mbold_goal_kind(cfg.task),
            check=EvalSettings(steps=cfg.eval_steps, num_envs=cfg.eval_envs, seed=cfg.seed),
        )  # fmt: skip

    def eval_settings(self) -> EvalSettings:
        """One episode of ``eval_steps`` per test goal in pixel envs, ``eval_envs`` at a time."""
        cfg = self.cfg
        return EvalSettings(
            steps=cfg.eval_steps, num_envs=cfg.eval_envs, seed=cfg.seed,
            parallel=cfg.env_workers,
            env_kwargs={"from_pixels": True, "image_size": cfg.image_size},
        )  # fmt: skip

    def _eval_nets(self) -> tuple[nn.Module, nn.Module, nn.Module | None]:
        """The distance, predictor and GCBC the policies use: CPU copies off the CPU.

        The envs give CPU tensors, so a run trained elsewhere is evaluated on copies, leaving
        the trained modules as they are; the copies live for one :meth:`evaluate`.
        """
        if self._cpu_copies is not None:
            return self._cpu_copies
        nets = (self.distance_loss, self.predictor, self.gcbc_loss)
        if torch.device(self.cfg.device).type != "cpu":
            nets = tuple(None if m is None else copy.deepcopy(m).cpu() for m in nets)
        return nets  # type: ignore[return-value]

    def eval_modules(self) -> list[nn.Module]:
        """The networks the policies use (:meth:`_eval_nets`)."""
        return [m for m in self._eval_nets() if m is not None]

    def evaluate(self) -> list[dict[str, Any]] | None:
        """Every method on the run's test goals (pixel envs), then the distance heatmap."""
        self._cpu_copies = self._eval_nets()
        try:
            rows = super().evaluate()
            if self.cfg.heatmap:
                with eval_mode(self.eval_modules()):
                    self.distance_heatmap(self.test_goals(), self._cpu_copies[0])
        finally:
            self._cpu_copies = None
        return rows

    def make_policy(
        self,
        method: str,
        env: Any,
        distance_loss: nn.Module | None = None,
        predictor: nn.Module | None = None,
        gcbc_loss: nn.Module | None = None,
    ) -> Any:
        """The controller of one evaluated method, for the batched pixel ``env``.

        Args:
            method: one of ``methods``.
            env: the batched evaluation env (its specs).
            distance_loss: the trained distance loss (eval mode); default the recipe's own
                (its CPU copy during :meth:`evaluate`).
            predictor: the trained frame predictor (eval mode); default the recipe's own.
            gcbc_loss: the trained GCBC loss (eval mode); default the recipe's own.

        Returns:
            A TensorDict policy writing ``"action"``.

        Raises:
            ValueError: for ``gcbc`` when it was not trained (not in ``methods``).
        """
        cfg = self.cfg
        own = self._eval_nets()
        distance_loss = own[0] if distance_loss is None else distance_loss
        predictor = own[1] if predictor is None else predictor
        if method == "actor":
            return actor_policy(distance_loss)
        if method == "gcbc":
            gcbc_loss = own[2] if gcbc_loss is None else gcbc_loss
            if gcbc_loss is None:
                raise ValueError("gcbc was not trained: it trains when 'gcbc' is in methods")
            return actor_policy(gcbc_loss)
        if method == "random":
            return random_policy(env.action_spec)
        if method == "q_shooting":
            return ImageQShootingPolicy(distance_loss, env.action_spec, cfg.shooting_actions)
        if method == "cem_distance":

            def distance(frame: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
                td = TensorDict({PIXELS: frame, GOAL_PIXELS: goal}, batch_size=frame.shape[:1])
                return distance_loss.distance(td)  # MBOLD Eq. 3 on the last predicted frame

            cost = CallableCost(distance)
        else:
            cost = LastStateMSECost()  # pixel MSE, Visual Foresight
        return make_cem_planner(
            predictor,
            cost,
            env,
            cfg,
            observation_key=PIXELS,
            goal_key=GOAL_PIXELS,
            autocast_dtype=torch.bfloat16 if cfg.cem_bf16 else None,
        )

    @torch.no_grad()
    def distance_heatmap(
        self, goals: TensorDict, distance_loss: nn.Module | None = None
    ) -> dict[str, torch.Tensor]:
        """MBOLD's figure 6 from pixels: the learned distance as the hand or object moves.

        Test goal 0's scene is rendered with the hand (reach tasks: driven there through its
        mocap body) or the object (object tasks: its free joint) at each point of a
        ``heatmap_grid`` x ``heatmap_grid`` x-y grid at the goal's height; each render is scored
        against goal 0's goal image. Panels: the learned image distance, the pixel MSE to the
        goal image (grey levels squared) and the true Euclidean distance (cm) from the position
        the hand or object reached (the arm may stop short of a grid point) to the goal.
        Writes ``distance_heatmap.png`` and ``distance_heatmap.pt`` into the run folder.

        Args:
            goals: the test goals (with ``goal_qpos`` / ``goal_qvel``).
            distance_loss: the distance to draw (eval mode, CPU); default the recipe's.

        Returns:
            The maps, name -> ``(grid, grid)`` (rows: y, columns: x).
        """
        cfg = self.cfg
        dl = self.distance_loss if distance_loss is None else distance_loss
        spec = get_task(cfg.task)
        env = make_goal_env(spec, from_pixels=True, image_size=cfg.image_size)
        try:
            options = {k: goals[k][0].numpy() for k in ("desired_goal", "goal_qpos", "goal_qvel")}
            obs, _ = env.reset(seed=int(goals["reset_seed"][0]), options=options)
            goal_image = torch.as_tensor(obs[GOAL_PIXELS])
            goal = goals["desired_goal"][0].double()
            w, n = cfg.heatmap_half_width, cfg.heatmap_grid
            xs = torch.linspace(-w, w, n, dtype=torch.float64) + float(goal[0])
            ys = torch.linspace(-w, w, n, dtype=torch.float64) + float(goal[1])
            gx, gy = torch.meshgrid(xs, ys, indexing="xy")
            pos = torch.stack([gx, gy, torch.full_like(gx, float(goal[2]))], -1).reshape(-1, 3)
            start, renders, achieved = env.get_sim_state(), [], []
            for p in pos:
                env.set_sim_state(start)
                env.place_achieved_goal(p.numpy())
                renders.append(torch.as_tensor(env.render()))
                achieved.append(torch.as_tensor(env.achieved_goal()))  # where it got to
        finally:
            env.close()
        frames = torch.stack(renders)
        pairs = TensorDict(
            {PIXELS: frames, GOAL_PIXELS: goal_image.expand_as(frames)}, batch_size=[len(frames)]
        )
        learned = torch.cat([dl.distance(chunk) for chunk in pairs.split(256)])
        mse = LastStateMSECost()(frames.unsqueeze(1), goal_image.expand_as(frames))  # CEM's
        panels = {
            "learned image distance (CQL-TD3)": learned,
            "pixel MSE to the goal image": mse,  # Visual Foresight's cost (MBOLD's figure 6)
            "true distance (cm)": 100.0 * (torch.stack(achieved) - goal).norm(dim=-1).float(),
        }
        maps = {k: v.reshape(n, n).cpu() for k, v in panels.items()}
        what = "hand" if achieved_slice(cfg.task).start == 0 else "object"
        save_heatmaps(maps, xs, ys, goal, what, self.run_dir / "distance_heatmap")
        return maps
