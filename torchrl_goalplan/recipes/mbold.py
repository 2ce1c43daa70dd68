"""MBOLD on flat states: a CQL-TD3 dynamical distance, a state predictor, CEM on the distance.

Tian et al., "Model-Based Visual Planning with Self-Supervised Functional Distances", ICLR 2021
(arXiv 2012.15373), with flat Meta-World states instead of images (``docs/mbold.md`` lists the
deviations and the measured numbers). One training step is one distance update and one
predictor update:

* the distance: :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (TD3 with twin critics,
  target policy noise 0.1 / 0.2, rewards ``(1, 10)``, gamma 0.8, Lagrangian CQL over 10
  uniform actions with tau 3.0, ``SoftUpdate(eps=0.995)``) on batches of a
  :class:`~torchrl_goalplan.data.GoalRelabelReplayBuffer`: 50% geometric future positives
  (p = 0.3), 50% proprio nearest-neighbour negatives, the goal indicator an exact match of the
  next achieved goal (MBOLD's ``1[s_{t+1} = g]``);
* the predictor: :class:`~torchrl_goalplan.modules.state_predictor.ResidualStatePredictor`
  with :class:`~torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss` (Eq. 1) on
  ``[64, h + 1]`` windows of TorchRL's ``SliceSampler``.

``impl: fused`` (the default) computes the same update with
:class:`~torchrl_goalplan.recipes.fused.FusedDistanceUpdate` and
:class:`~torchrl_goalplan.recipes.fused.FusedPredictionUpdate` on the loss modules' own
parameters; ``impl: modules`` calls the loss modules (the reference, and the path for options
the fused one does not cover). Both write the same checkpoints.

Evaluation (``methods``) on fixed test goals: ``cem_distance`` (CEM through the predictor,
scored by the learned distance of the last predicted state, MBOLD's Eq. 3), ``cem_state_mse``
(the same CEM scored by the achieved-goal MSE), ``cem_temporal`` (the same CEM scored by a
temporal-distance regression, MBOLD appendix C.2), ``actor`` (the TD3 actor alone),
``q_shooting`` (argmax of ``min_i Q_i`` over 100 uniform actions per step, appendix C.3),
``gcbc`` (goal-conditioned behaviour cloning on future-uniform goals) and ``random``. The
temporal regression and GCBC are trained only when evaluated, one batch per step beside the
distance. After the methods, MBOLD's figure-6 heatmap of the distances around test goal 0
(``heatmap``). Object tasks (push) keep only test goals that zero actions do not reach.

Deviations from MBOLD, all switchable: the critics and the actor see standardised inputs and
the goal relative to the achieved goal in the state (``input_norm``, ``relative_goal``: without
them the critic ignores mm-scale goal differences, see ``docs/mbold.md``); optional reset
overrides of the Meta-World tasks (``reset_hand_z``, ``reset_obj_offset``) and random
negatives (``random_goal_fraction``).

Examples:
    >>> cfg = MBOLDConfig.from_sources(preset="quick")
    >>> cfg.task, cfg.steps, cfg.impl
    ('reach-v3', 3000, 'fused')
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe, TrainConfig

__all__ = [
    "MBOLDConfig",
    "MBOLDRecipe",
    "PairMLP",
    "QShootingPolicy",
    "StandardizedInputs",
    "achieved_slice",
    "actor_policy",
    "distance_update",
    "goal_strategies",
    "make_cem_planner",
    "make_test_goals",
    "prediction_update",
    "random_policy",
]

METHODS = (
    "cem_distance", "cem_state_mse", "cem_temporal", "actor", "q_shooting", "gcbc", "random",
)  # fmt: skip
#: task families the state recipe runs on (a generic "robotics" GoalEnv has no goal images and
#: no known reset structure, but nothing here needs them: it is allowed too)
FAMILIES = ("metaworld", "fetch", "pointmaze", "antmaze", "robotics", "ogbench")


def achieved_slice(task: str) -> slice:
    """Indices of the achieved goal inside the flat state of ``task`` (the task table's).

    Raises:
        ValueError: if the task's ``achieved_indices`` are not one contiguous run.

    Examples:
        >>> achieved_slice("push-v3")
        slice(4, 7, None)
        >>> achieved_slice("AntMaze_UMaze-v5")
        slice(0, 2, None)
    """
    from torchrl_goalplan.envs import get_task

    idx = get_task(task).achieved_indices
    if list(idx) != list(range(idx[0], idx[0] + len(idx))):
        raise ValueError(f"{task}: achieved_indices {idx} are not contiguous")
    return slice(idx[0], idx[0] + len(idx))


class StandardizedInputs(nn.Module):
    """Calls ``net((s - mu_s) / sd_s [, (g - s[slice]) / 1 cm], (g - mu_g) / sd_g, *rest)``.

    The input normalisation of MBOLD's goal-conditioned networks on flat states: state and
    goal standardised with dataset statistics, and (``relative``) the goal minus its achieved
    counterpart in the state, in centimetres, appended to the state features.

    Args:
        net: a goal-conditioned network ``net(s, g, *rest)``.
        observation: ``(N, D)`` states whose statistics are used.
        goal: ``(N, G)`` goals whose statistics are used.
        relative: append the relative goal.
        goal_slice: where the achieved goal sits in the state.
        standardize: standardise with the statistics (``False``: raw state and goal, only the
            relative goal is added; an ablation).

    Examples:
        >>> from torchrl_goalplan.modules import GCStateActor
        >>> s, g = torch.randn(100, 6), torch.randn(100, 3)
        >>> net = StandardizedInputs(GCStateActor(9, 3, 2, num_cells=(8,)), s, g, relative=True)
        >>> net(s[:4], g[:4]).shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        net: nn.Module,
        observation: torch.Tensor,
        goal: torch.Tensor,
        relative: bool = False,
        goal_slice: slice = slice(0, 3),
        standardize: bool = True,
    ) -> None:
        super().__init__()
        self.net = net
        self.relative = relative
        self.goal_slice = goal_slice
        self.default_in_keys = net.default_in_keys
        for name, x in (("obs", observation), ("goal", goal)):
            std = x.std(0)
            loc, scale = x.mean(0), torch.where(std > 1e-6, std, torch.ones_like(std))
            if not standardize:
                loc, scale = torch.zeros_like(loc), torch.ones_like(scale)
            self.register_buffer(f"{name}_loc", loc)
            self.register_buffer(f"{name}_scale", scale)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, *rest: torch.Tensor):
        """Standardises the state and goal, then calls the wrapped network."""
        s = (observation - self.obs_loc) / self.obs_scale
        g = (goal - self.goal_loc) / self.goal_scale
        if self.relative:
            s = torch.cat([s, (goal - observation[..., self.goal_slice]) / 0.01], -1)
        return self.net(s, g, *rest)


class PairMLP(nn.Module):
    """``d(s, g) = MLP([s, g])``, batch norm and ReLU after each hidden layer (MBOLD C.2).

    The network of MBOLD's temporal-distance regression baseline.

    Args:
        obs_dim: size of the state input.
        goal_dim: size of the goal input.
        cells: hidden widths (MBOLD: 5 x 256).

    Examples:
        >>> PairMLP(6, 3, (16, 16))(torch.randn(5, 6), torch.randn(5, 3)).shape
        torch.Size([5, 1])
    """

    default_in_keys = ("observation", "desired_goal")

    def __init__(self, obs_dim: int, goal_dim: int, cells: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim + goal_dim
        for c in cells:
            layers += [nn.Linear(width, c), nn.BatchNorm1d(c), nn.ReLU()]
            width = c
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``(*B, 1)`` distances."""
        x = torch.cat([observation, goal], -1)
        return self.net(x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], 1)


class QShootingPolicy:
    """MBOLD's "Q-function only" random shooting (appendix C.3).

    At every step: ``argmax_a min_i Q_i(s, a, g)`` over ``num_actions`` uniform actions. A
    critic that scores several actions per input (``scores_action_candidates``, the image
    critic) gets the ``(B, N, A)`` actions in one call on the ``B`` inputs, each encoded once.

    Args:
        loss: the trained :class:`~torchrl_goalplan.objectives.GCDistanceLoss`.
        action_spec: the env's action spec (bounds of the uniform actions).
        num_actions: candidates per step.
    """

    #: The observation keys the critics read (the image recipe's subclass: the frames).
    keys: tuple[str, ...] = ("observation", "desired_goal")

    def __init__(self, loss: nn.Module, action_spec: Any, num_actions: int = 100) -> None:
        self.loss = loss
        self.num_actions = num_actions
        a = action_spec.shape[-1]
        self.low = action_spec.space.low.reshape(-1, a)[0]
        self.high = action_spec.space.high.reshape(-1, a)[0]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        """Writes ``"action"`` for every env of ``td`` (batch ``[B]``)."""
        b, n = td.shape[0], self.num_actions
        u = torch.rand(b, n, self.low.numel(), device=self.low.device)
        actions = self.low + (self.high - self.low) * u  # (B, N, A)
        if getattr(self.loss, "_scores_action_candidates", False):  # each pair encoded once
            cand = td.select(*self.keys).clone(False)
        else:
            cand = td.select(*self.keys).unsqueeze(1).expand(b, n).clone(False)
        cand["action"] = actions
        best = self.loss.action_value(cand).argmax(1)  # (B, N) values either way
        td["action"] = actions[torch.arange(b, device=best.device), best]
        return td


def make_cem_planner(predictor: nn.Module, cost: Any, env: Any, cfg: Any, **kwargs: Any) -> Any:
    """MBOLD's CEM planner through ``predictor``, scored by ``cost``, sized by ``cfg``.

    Args:
        predictor: the action-conditioned prediction model.
        cost: the planner's cost (learned distance, state MSE, ...).
        env: the batched env (its specs).
        cfg: any object with ``cem_candidates``, ``cem_iterations``, ``cem_elites``,
            ``cem_horizon``, ``cem_replan_every`` (and optionally ``cem_beta``,
            ``cem_warm_start``), as :class:`MBOLDConfig`.
        **kwargs: more :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`
            arguments (keys of image observations, ``autocast_dtype``, ...).

    Returns:
        The planner, a TorchRL policy.
    """
    from torchrl_goalplan.planners import GoalConditionedCEMPlanner

    for name, key in (("cem_beta", "beta"), ("cem_warm_start", "warm_start")):
        if hasattr(cfg, name):
            kwargs.setdefault(key, getattr(cfg, name))
    from torchrl_goalplan.planners import MBOLD_INIT_STD

    init_std = getattr(cfg, "cem_init_std", None)
    if init_std is None:  # MBOLD's std is for the Sawyer's 4-d actions; 0.6 is its xy value
        init_std = MBOLD_INIT_STD if env.action_spec.shape[-1] == len(MBOLD_INIT_STD) else (0.6,)
    kwargs.setdefault("init_std", list(init_std) if len(init_std) > 1 else float(init_std[0]))
    return GoalConditionedCEMPlanner(
        predictor,
        cost,
        env=env,
        num_candidates=cfg.cem_candidates,
        num_iterations=cfg.cem_iterations,
        num_elites=cfg.cem_elites,
        horizon=cfg.cem_horizon,
        replan_every=cfg.cem_replan_every,
        **kwargs,
    )


def save_heatmaps(
    maps: dict[str, torch.Tensor],
    xs: torch.Tensor,
    ys: torch.Tensor,
    goal: torch.Tensor,
    what: str,
    path: Path,
) -> None:
    """Writes MBOLD's figure-6 panels to ``path.png`` and the maps to ``path.pt``.

    Args:
        maps: panel name -> ``(len(ys), len(xs))`` map (rows: y); names starting with
            ``"learned"`` are drawn on a log scale.
        xs: the grid's x coordinates.
        ys: the grid's y coordinates.
        goal: the goal (its first two coordinates are starred).
        what: what moves over the grid (``"hand"``, ``"object"``), for the axis labels.
        path: the files' path without suffix.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    torch.save({"x": xs, "y": ys, "maps": maps, "goal": goal}, path.with_suffix(".pt"))
    fig, axes = plt.subplots(1, len(maps), figsize=(4.2 * len(maps), 3.6), squeeze=False)
    for ax, (name, dist) in zip(axes[0], maps.items(), strict=True):
        log = name.startswith("learned")
        im = ax.imshow(
            dist.clamp_min(1.0 if log else 0.0).numpy(), origin="lower", cmap="viridis",
            norm=matplotlib.colors.LogNorm() if log else None,
            extent=[float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])],
        )  # fmt: skip
        ax.plot(float(goal[0]), float(goal[1]), marker="*", color="red", markersize=12)
        ax.set_xlabel(f"{what} x (m)")
        ax.set_ylabel(f"{what} y (m)")
        ax.set_title(name + (" (log)" if log else ""), fontsize=9)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)


def goal_strategies(
    geometric_p: float, negative_fraction: float, random_fraction: float = 0.0
) -> dict[Any, float]:
    """MBOLD's goal mix of a distance batch: geometric future positives and negatives.

    Args:
        geometric_p: ``p`` of the geometric future offset of the positives (MBOLD: 0.3).
        negative_fraction: share of proprio nearest-neighbour negatives (MBOLD: 0.5).
        random_fraction: part of that share drawn uniformly from the dataset instead (not
            MBOLD's; 0).

    Returns:
        ``{strategy: weight}`` for :class:`~torchrl_goalplan.data.GoalRelabelReplayBuffer`.

    Examples:
        >>> sorted(type(s).__name__ for s in goal_strategies(0.3, 0.5, 0.2))
        ['FutureGeometricGoals', 'ProprioNeighborGoals', 'RandomGoals']
    """
    from torchrl_goalplan.data import FutureGeometricGoals, ProprioNeighborGoals, RandomGoals

    strategies: dict[Any, float] = {FutureGeometricGoals(geometric_p): 1.0 - negative_fraction}
    if negative_fraction - random_fraction > 0:
        strategies[ProprioNeighborGoals(1)] = negative_fraction - random_fraction
    if random_fraction > 0:
        strategies[RandomGoals()] = random_fraction
    return strategies


def distance_update(
    loss: nn.Module,
    updater: Any,
    optimizers: dict[str, torch.optim.Optimizer],
    batch: TensorDictBase,
    *,
    update_actor: bool,
) -> dict[str, torch.Tensor]:
    """One reference CQL-TD3 step of MBOLD's distance through the loss module, then the targets.

    Args:
        loss: the :class:`~torchrl_goalplan.objectives.GCDistanceLoss`.
        updater: its :class:`~torchrl.objectives.SoftUpdate`.
        optimizers: ``{"critic", "actor", "alpha"}`` (more are ignored).
        batch: a relabelled batch.
        update_actor: include the actor (TD3's delayed policy update).

    Returns:
        The four losses, the CQL penalty, alpha and the mean Q of the data actions (detached).
    """
    from torchrl_goalplan.recipes.fused import distance_step

    out = loss(batch)
    distance_step(optimizers, out, update_actor=update_actor)
    updater.step()
    keys = ("loss_actor", "loss_qvalue", "loss_cql", "loss_alpha", "cql_penalty", "alpha")
    metrics = {k: out[k].detach() for k in keys}
    metrics["q_data"] = out["pred_value"].detach().mean()
    return metrics


def prediction_update(
    loss: nn.Module, optimizer: torch.optim.Optimizer, windows: TensorDictBase
) -> dict[str, torch.Tensor]:
    """One step of the multi-step prediction loss (MBOLD Eq. 1) on ``[B, h + 1]`` windows.

    Args:
        loss: the :class:`~torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss`.
        optimizer: the predictor's optimiser.
        windows: the windows.

    Returns:
        ``loss_prediction`` and ``prediction_error_last`` (the error of step ``h``), detached.
    """
    out = loss(windows)
    optimizer.zero_grad(set_to_none=True)
    out["loss_prediction"].backward()
    optimizer.step()
    return {
        "loss_prediction": out["loss_prediction"].detach(),
        "prediction_error_last": out["error_last"].detach(),
    }


def make_test_goals(
    run_dir: str | Path,
    task: str,
    num_goals: int,
    goal_seed: int,
    *,
    eval_steps: int = 30,
    eval_envs: int = 10,
    seed: int = 0,
    horizon: int | None = None,
    noise_std: tuple[float, ...] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> TensorDict:
    """MBOLD's fixed test goals of a run: loaded from ``run_dir``, made and saved the first time.

    Reach: the final achieved goals of held-out random rollouts
    (:func:`~torchrl_goalplan.recipes.common.fixed_test_goals` when nothing is overridden).
    Object tasks (push): after some resets the object slides several cm on its own, so a goal
    could be reached with zero actions; 3x the goals are generated (60-step rollouts unless
    ``horizon`` says otherwise) and the first ``num_goals`` that zero actions (over
    ``eval_steps``) do *not* reach are kept, so fewer may come back.

    Args:
        run_dir: the run folder.
        task: a Meta-World task id.
        num_goals: how many goals.
        goal_seed: seed of the generator (held out from the data's seed).
        eval_steps: steps of the zero-action check (the test episodes' length).
        eval_envs: envs stepped together for that check.
        seed: seed of those envs.
        horizon: steps of the goal-making rollouts (``None``: the episode length; object
            tasks 60).
        noise_std: std of the rollouts' correlated noise (``None``: the generator's default).
        env_kwargs: reset overrides of :func:`~torchrl_goalplan.envs.make_env`.

    Returns:
        The goals, with the simulator states they were taken from (``goal_qpos`` /
        ``goal_qvel``), which pixel envs render as goal images.
    """
    from torchrl_goalplan.envs import (
        generate_test_goals,
        get_task,
        load_test_goals,
        save_test_goals,
    )
    from torchrl_goalplan.recipes.common import evaluate_on_goals, fixed_test_goals

    spec = get_task(task)
    if spec.test_goal_method != "random_rollout":  # the env's own goals (Fetch, mazes, ...)
        return fixed_test_goals(run_dir, task, num_goals, goal_seed)
    obj = achieved_slice(task).start != 0
    if not obj and horizon is None and not env_kwargs and noise_std is None:
        return fixed_test_goals(run_dir, task, num_goals, goal_seed)
    suffix = "_active" if obj else ""
    path = Path(run_dir) / f"test_goals_{task}_n{num_goals}_seed{goal_seed}{suffix}.pt"
    if path.exists():
        return load_test_goals(path, task=task)
    kwargs = dict(seed=goal_seed, noise_std=noise_std, **(env_kwargs or {}))
    if not obj:
        goals = generate_test_goals(task, num_goals, horizon=horizon, **kwargs)
    else:
        pool = generate_test_goals(task, 3 * num_goals, horizon=horizon or 60, **kwargs)
        passive = evaluate_on_goals(
            task, pool, _zero_actions, num_envs=eval_envs, steps=eval_steps, seed=seed,
            policy_needs_env=True, env_kwargs=env_kwargs,
        )["final_distance"]  # fmt: skip
        goals = pool[passive > get_task(task).success_threshold][:num_goals]
    save_test_goals(goals, path, task=task)
    return goals


def _zero_actions(env: Any) -> Any:
    """A policy doing nothing (zero actions) in the batched ``env``."""
    zeros = env.action_spec.zero()

    def policy(td: TensorDictBase) -> TensorDictBase:
        td["action"] = zeros.clone()
        return td

    return policy


def actor_policy(loss: nn.Module) -> Any:
    """The actor of a trained loss module as a TensorDict policy.

    Args:
        loss: a :class:`~torchrl_goalplan.objectives.GCDistanceLoss` (its TD3 actor), or any
            loss with ``actor_network`` and ``actor_network_params`` (e.g. GCSL's).

    Returns:
        ``policy(td) -> td`` with ``"action"`` written.
    """
    actor, params = loss.actor_network, loss.actor_network_params

    def policy(td: TensorDictBase) -> TensorDictBase:
        with params.to_module(actor):
            return actor(td)

    return policy


def random_policy(action_spec: Any) -> Any:
    """Uniform random actions from ``action_spec``: the chance level of the test goals.

    Args:
        action_spec: the (batched) env's action spec.

    Returns:
        ``policy(td) -> td`` with ``"action"`` written.
    """

    def policy(td: TensorDictBase) -> TensorDictBase:
        td["action"] = action_spec.rand()
        return td

    return policy


@dataclass
class MBOLDConfig(TrainConfig):
    """MBOLD on flat states of any goal task; defaults are MBOLD's where it has one."""

    task: str = "reach-v3"
    "Task id of torchrl_goalplan.envs.make_env (any state task; MBOLD's are Meta-World's)."
    dataset_root: str = ""
    "LeRobot dataset folder; collected there if missing ('' -> <run_dir>/dataset). A path "
    "ending in .npz is an OGBench dataset file (read, never collected)."
    num_episodes: int = 2000
    "Random episodes collected when the dataset does not exist (MBOLD: 10,000)."
    episode_steps: int = 30
    "Steps per collected episode (MBOLD: 30)."
    collect_envs: int = 1
    "Envs stepped together while collecting."
    noise_std: tuple[float, ...] | None = None
    "Std of the correlated-noise collection policy, 1 or action_dim values (None: its default)."
    reset_hand_z: float | None = None
    "Meta-World initial hand height (m) of collection, test goals and evaluation (None: default)."
    reset_obj_offset: float | None = None
    "push: the puck resets within +-this (m) of the hand's initial xy (None: the env default)."
    distance_cells: tuple[int, ...] = (256, 256)
    "Hidden widths of the critics and the actor."
    distance_batch_size: int = 64
    "Relabelled transitions per distance update (MBOLD: 64)."
    distance_lr: float = 3e-4
    "Adam lr of critics and actor (MBOLD: 3e-4)."
    alpha_lr: float = 1e-3
    "Adam lr of the CQL log-alpha (MBOLD: 1e-3)."
    gamma: float = 0.8
    "Discount (MBOLD: 0.8)."
    cql_tau: float = 3.0
    "Lagrangian CQL slack (MBOLD: 3.0, tuned with the (1, 10) rewards)."
    reward_scheme: tuple[float, float] = (1.0, 10.0)
    "(r_step, r_goal) of the distance's MDP: (1, 10) MBOLD's code, (0, 1) the paper's."
    polyak: float = 0.995
    "SoftUpdate eps of the target networks (MBOLD: 0.995)."
    policy_delay: int = 1
    "Actor update every N critic updates (MBOLD's code: 1)."
    geometric_p: float = 0.3
    "p of the geometric future offset of positive goals (MBOLD: 0.3)."
    negative_fraction: float = 0.5
    "Fraction of proprio nearest-neighbour negative goals per batch (MBOLD: 0.5)."
    random_goal_fraction: float = 0.0
    "Part of negative_fraction drawn uniformly from the whole dataset instead (not MBOLD's: 0)."
    train_success: Literal["exact", "threshold"] = "exact"
    "Goal indicator: exact (next state's achieved goal equals the goal, MBOLD) or threshold."
    relative_goal: bool = True
    "Also feed (goal - achieved goal in the state) / 1 cm to critics and actor (not MBOLD's)."
    input_norm: bool = True
    "Standardise state and goal with the dataset's statistics before the MLPs (not MBOLD's)."
    predictor_cells: tuple[int, ...] = (256, 256)
    "Hidden widths of the residual state predictor."
    predictor_batch_size: int = 64
    "Windows of horizon + 1 steps per predictor update."
    predictor_lr: float = 1e-3
    "Adam lr of the predictor."
    impl: Literal["fused", "modules"] = "fused"
    "Update path: fused (plain tensors on the loss modules' parameters) or modules (reference)."
    compile: bool = False
    "torch.compile the fused distance losses (needs impl fused)."
    num_goals: int = 100
    "Fixed test goals (MBOLD: 100)."
    goal_seed: int = 1234
    "Seed of the test goals (held out: not the collection seed)."
    eval_envs: int = 10
    "Envs stepped together during evaluation."
    eval_steps: int = 30
    "Steps per test episode (MBOLD: 30)."
    methods: tuple[str, ...] = ("cem_distance", "cem_state_mse", "actor", "q_shooting")
    "Evaluated: cem_distance, cem_state_mse, cem_temporal, actor, q_shooting, gcbc, random."
    cem_candidates: int = 200
    "CEM samples per iteration."
    cem_iterations: int = 3
    "CEM iterations."
    cem_elites: int = 10
    "CEM elites."
    cem_horizon: int = 13
    "Planned actions = predictor horizon (MBOLD: 13)."
    cem_replan_every: int = 6
    "Actions executed per plan."
    cem_init_std: tuple[float, ...] | None = None
    "CEM's initial std per action dim (None: MBOLD's 0.6, 0.6, 0.3, 0.3 for 4-d actions, else 0.6)."
    cem_beta: float = 0.5
    "Correlated-noise coefficient of the CEM samples."
    cem_bf16: bool = False
    "Plan under bfloat16 autocast (faster only with native bfloat16 matmuls: GPUs, AMX CPUs)."
    shooting_actions: int = 100
    "Uniform actions per step of q_shooting (MBOLD C.3: 100)."
    temporal_maxdist: float = 10.0
    "cem_temporal: clip of the regressed step count (MBOLD C.2: 10)."
    temporal_cells: tuple[int, ...] = (256,) * 5
    "cem_temporal: hidden widths of the regression MLP (MBOLD C.2: 5 x 256, batch norm)."
    test_goal_horizon: int | None = None
    "Steps of the random rollouts that make test goals (None: episode length; object tasks 60)."
    heatmap: bool = True
    "Write MBOLD's figure-6 heatmap of the distances around test goal 0 (distance_heatmap.png)."
    heatmap_half_width: float = 0.1
    "Half width (m) of the heatmap's x-y grid."

    presets = {
        "quick": {"num_episodes": 200, "steps": 3000, "checkpoint_every": 1000, "num_goals": 20},
        "paper": {"num_episodes": 10000, "steps": 100_000, "checkpoint_every": 5000},
        # OGBench's navigate tasks (docs/ogbench.md): its datasets (collected beforehand) and
        # protocol (its 5 tasks, 1000-step episodes, success = reached at any step), 10
        # episodes per task instead of 50 (CEM's cost). Changed from MBOLD's 30-step tasks so
        # the distance spans a maze: gamma 0.99 (OGBench's value methods), the paper's (0, 1)
        # rewards with CQL's slack scaled to their Q range (3.0 x 1 / 5), future goals at
        # p = 1 - gamma (mean offset 100 steps, not 3); batch 256 (updates are overhead-bound).
        # Measured (docs/ogbench.md): that slack cannot be met (the CQL gap of a Q that is flat
        # in the action is log of the action box's volume, log 4 = 1.39 for 2-d actions), so
        # CQL's alpha grows to ~1e3 and Q sinks below 0 on the data; Q still ranks states by
        # distance (the planners rank by it). Kept as the table in the docs ran it.
        "ogbench": {
            "task": "pointmaze-medium-navigate-v0",
            "episode_steps": 1000,
            "eval_steps": 1000,
            "gamma": 0.99,
            "reward_scheme": (0.0, 1.0),
            "cql_tau": 0.6,
            "geometric_p": 0.01,
            "distance_batch_size": 256,
            "steps": 10_000,
            "log_every": 500,
            "checkpoint_every": 5000,
            "keep_checkpoints": 20,
            "num_goals": 50,
            "eval_envs": 50,
            "methods": ("cem_distance", "actor"),
            "heatmap": False,
        },
    }

    def validate(self) -> None:
        """Check the fields.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        spec = self.check_task(*FAMILIES)
        if spec.resets != "mbold" and (
            self.reset_hand_z is not None or self.reset_obj_offset is not None
        ):
            raise ConfigError(
                f"reset_hand_z and reset_obj_offset change MBOLD's Meta-World resets; "
                f"{self.task} has none"
            )
        if self.cem_init_std is not None and (
            len(self.cem_init_std) not in (1, spec.action_dim) or min(self.cem_init_std) <= 0
        ):
            raise ConfigError(
                f"cem_init_std needs 1 or {spec.action_dim} positive values, got "
                f"{self.cem_init_std}"
            )
        self.check_choices("methods", METHODS, allow_empty=True)
        from torchrl_goalplan.objectives.gc_distance import _check_reward_scheme

        try:  # the loss's own check, as a ConfigError before anything is built
            _check_reward_scheme(self.gamma, tuple(self.reward_scheme))
        except ValueError as err:
            raise ConfigError(str(err)) from err
        if not 0.0 <= self.negative_fraction <= 1.0:
            raise ConfigError(f"negative_fraction must be in [0, 1], got {self.negative_fraction}")
        if not 0.0 <= self.random_goal_fraction <= self.negative_fraction:
            raise ConfigError(
                f"random_goal_fraction must be in [0, negative_fraction = "
                f"{self.negative_fraction}], got {self.random_goal_fraction}"
            )
        if self.reset_obj_offset is not None and self.reset_obj_offset <= 0:
            raise ConfigError(f"reset_obj_offset must be > 0, got {self.reset_obj_offset}")
        if self.heatmap_half_width <= 0:
            raise ConfigError(f"heatmap_half_width must be > 0, got {self.heatmap_half_width}")
        if not 0.0 < self.geometric_p < 1.0:
            raise ConfigError(f"geometric_p must be in (0, 1), got {self.geometric_p}")
        if self.noise_std is not None and (
            len(self.noise_std) not in (1, spec.action_dim) or min(self.noise_std) < 0
        ):
            raise ConfigError(
                f"noise_std needs 1 or {spec.action_dim} non-negative values, got {self.noise_std}"
            )
        if self.cem_horizon + 1 > self.episode_steps:
            raise ConfigError(
                f"cem_horizon + 1 = {self.cem_horizon + 1} does not fit in "
                f"{self.episode_steps}-step episodes (episode_steps)"
            )
        if not 1 <= self.cem_replan_every <= self.cem_horizon:  # checked before training
            raise ConfigError(
                f"cem_replan_every must be in [1, cem_horizon = {self.cem_horizon}], "
                f"got {self.cem_replan_every}"
            )
        if self.compile and self.impl != "fused":
            raise ConfigError("compile needs impl: fused (the loss modules do not compile well)")
        self.check_at_least(
            1, "distance_batch_size", "predictor_batch_size", "num_goals", "eval_envs"
        )

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """Reset overrides passed to ``make_env`` and the test-goal generator ({}: defaults)."""
        from torchrl_goalplan.envs.adapters import default_metaworld_reset_config

        kwargs: dict[str, Any] = {}
        if self.reset_hand_z is not None:
            base = default_metaworld_reset_config(self.task)
            kwargs["hand_low"] = [*base.hand_low[:2], self.reset_hand_z]
            kwargs["hand_high"] = [*base.hand_high[:2], self.reset_hand_z]
        if self.reset_obj_offset is not None:
            kwargs["obj_offset"] = self.reset_obj_offset
        return kwargs


class MBOLDRecipe(Recipe):
    """MBOLD's distance and predictor training, and the planners it evaluates.

    Args:
        cfg: the config.
    """

    name = "mbold"
    config_cls = MBOLDConfig

    # ------------------------------------------------------------------ build
    def build(self) -> None:
        """Data, buffers, networks, losses, optimisers and the update path."""
        cfg = self.cfg
        from torchrl_goalplan.recipes.common import recipe_dataset

        std = None
        if cfg.noise_std is not None:
            std = cfg.noise_std[0] if len(cfg.noise_std) == 1 else list(cfg.noise_std)
        data = recipe_dataset(
            self,
            policy="correlated_noise",
            policy_kwargs={} if std is None else {"std": std},
            env_kwargs=cfg.env_kwargs,
        )
        self.setup(data)

    def setup(self, data: TensorDict) -> None:
        """Buffers, networks, losses, optimisers and the update path on a loaded dataset.

        Args:
            data: flat transitions with the keys of
                :func:`~torchrl_goalplan.data.load_lerobot_dataset` (``observation``,
                ``achieved_goal``, ``proprio``, ``action``, ``episode`` and ``("next", ...)``).
        """
        self.data = data
        self._build_buffers(data)
        self._build_models(data)
        self._build_baselines(data)

    def _build_buffers(self, data: TensorDict) -> None:
        from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

        from torchrl_goalplan.data import (
            ExactMatchSuccess,
            GoalRelabelReplayBuffer,
            ThresholdSuccess,
        )

        cfg, n = self.cfg, data.shape[0]
        exact = cfg.train_success == "exact"
        self.distance_rb = GoalRelabelReplayBuffer(
            goal_strategies(cfg.geometric_p, cfg.negative_fraction, cfg.random_goal_fraction),
            success_fn=ExactMatchSuccess() if exact else ThresholdSuccess.for_task(cfg.task),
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
        self.predictor_rb.extend(data.select("observation", "action", "episode"))

    def _build_models(self, data: TensorDict) -> None:
        from torchrl.objectives import SoftUpdate

        from torchrl_goalplan.envs import get_task
        from torchrl_goalplan.modules import (
            GCStateActor,
            GCStateQValue,
            make_gc_actor,
            make_gc_qvalue,
        )
        from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
        from torchrl_goalplan.objectives import GCDistanceLoss
        from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
        from torchrl_goalplan.recipes.fused import FusedDistanceUpdate, FusedPredictionUpdate

        cfg = self.cfg
        spec = get_task(cfg.task)
        obs_dim, goal_dim, act_dim = spec.obs_dim, spec.goal_dim, spec.action_dim
        in_dim = obs_dim + (goal_dim if cfg.relative_goal else 0)
        nets = [
            self._inputs(cls(in_dim, goal_dim, act_dim, num_cells=cfg.distance_cells), data)
            for cls in (GCStateActor, GCStateQValue)
        ]
        # networks before losses: a loss's .to() leaves the network's own buffers behind
        nets = [net.to(cfg.device) for net in nets]
        self.distance_loss = GCDistanceLoss(
            make_gc_actor(nets[0]),
            make_gc_qvalue(nets[1]),
            gamma=cfg.gamma,
            cql_tau=cfg.cql_tau,
            reward_scheme=tuple(cfg.reward_scheme),
        ).to(cfg.device)
        self.updater = SoftUpdate(self.distance_loss, eps=cfg.polyak)
        half = obs_dim // 2  # Meta-World: [frame t, frame t-1]: velocity features
        self.predictor = ResidualStatePredictor(
            obs_dim,
            act_dim,
            num_cells=cfg.predictor_cells,
            difference_indices=(
                (range(half), range(half, obs_dim)) if spec.family == "metaworld" else None
            ),
        )
        self.predictor.fit_normalization(data["observation"], data["next", "observation"])
        self.predictor = self.predictor.to(cfg.device)
        self.prediction_loss = MultiStepPredictionLoss(
            self.predictor, horizon=cfg.cem_horizon, error_scale=self.predictor.delta_scale.clone()
        ).to(cfg.device)
        from torchrl_goalplan.recipes.common import adam as _adam

        dl = self.distance_loss
        self.optimizers = {
            "critic": _adam(dl.qvalue_network_params.values(True, True), cfg.distance_lr),
            "actor": _adam(dl.actor_network_params.values(True, True), cfg.distance_lr),
            "alpha": _adam([dl.log_alpha], cfg.alpha_lr),
            "predictor": _adam(self.predictor.parameters(), cfg.predictor_lr),
        }
        self.modules = {"distance_loss": dl, "predictor": self.predictor}
        self.distance_loss.train()
        if cfg.impl == "fused":
            self.fused_distance = FusedDistanceUpdate(
                dl,
                self.optimizers,
                polyak=cfg.polyak,
                policy_delay=cfg.policy_delay,
                compile=cfg.compile,
            )
            self.fused_prediction = FusedPredictionUpdate(
                self.prediction_loss, self.optimizers["predictor"]
            )

    def _inputs(self, net: nn.Module, data: TensorDict) -> StandardizedInputs:
        """``net`` behind the config's input normalisation (and relative goal)."""
        cfg = self.cfg
        return StandardizedInputs(
            net,
            data["observation"],
            data["achieved_goal"],
            relative=cfg.relative_goal,
            goal_slice=achieved_slice(cfg.task),
            standardize=cfg.input_norm,
        )

    def _build_baselines(self, data: TensorDict) -> None:
        """The temporal-regression distance (MBOLD C.2) and GCBC, when they are evaluated.

        Both train on pairs ``(s_t, g = achieved goal of s_t')`` with ``t'`` uniform after ``t``
        (``FutureUniformGoals``), one batch per step beside the distance and the predictor.
        """
        from tensordict.nn import TensorDictModule
        from torchrl.data import LazyTensorStorage

        from torchrl_goalplan.data import FutureUniformGoals, GoalRelabelReplayBuffer
        from torchrl_goalplan.envs import get_task
        from torchrl_goalplan.modules import GCStateActor, make_gc_actor
        from torchrl_goalplan.objectives.gcsl import GCSLLoss
        from torchrl_goalplan.objectives.temporal_distance import TemporalDistanceLoss
        from torchrl_goalplan.recipes.common import adam

        cfg, spec = self.cfg, get_task(self.cfg.task)
        self.temporal_loss = self.gcbc_loss = self.pairs_rb = None
        if "cem_temporal" not in cfg.methods and "gcbc" not in cfg.methods:
            return
        self.pairs_rb = GoalRelabelReplayBuffer(
            {FutureUniformGoals(): 1.0},
            storage=LazyTensorStorage(data.shape[0]),
            batch_size=cfg.distance_batch_size,
        )
        self.pairs_rb.extend(data)
        in_dim = spec.obs_dim + (spec.goal_dim if cfg.relative_goal else 0)
        if "cem_temporal" in cfg.methods:
            net = self._inputs(PairMLP(in_dim, spec.goal_dim, cfg.temporal_cells), data)
            net = net.to(cfg.device)
            module = TensorDictModule(net, ["observation", "desired_goal"], ["distance"])
            self.temporal_loss = TemporalDistanceLoss(module, maxdist=cfg.temporal_maxdist)
            self.temporal_loss.to(cfg.device)
            params = self.temporal_loss.distance_network_params.values(True, True)
            self.optimizers["temporal"] = adam(params, cfg.distance_lr)
            self.modules["temporal_loss"] = self.temporal_loss
        if "gcbc" in cfg.methods:
            net = GCStateActor(in_dim, spec.goal_dim, spec.action_dim, num_cells=cfg.distance_cells)
            net = self._inputs(net, data).to(cfg.device)
            self.gcbc_loss = GCSLLoss(make_gc_actor(net)).to(cfg.device)
            params = self.gcbc_loss.actor_network_params.values(True, True)
            self.optimizers["gcbc"] = adam(params, cfg.distance_lr)
            self.modules["gcbc_loss"] = self.gcbc_loss

    def _baseline_step(self) -> dict[str, torch.Tensor]:
        """One step of each trained baseline on a batch of future-uniform pairs."""
        metrics: dict[str, torch.Tensor] = {}
        if self.pairs_rb is None:
            return metrics
        pairs = self.draw(self.pairs_rb.sample).to(self.cfg.device)
        for name, loss_module, key in (
            ("temporal", self.temporal_loss, "loss_distance"),
            ("gcbc", self.gcbc_loss, "loss_actor"),
        ):
            if loss_module is None:
                continue
            loss = loss_module(pairs)[key]
            opt = self.optimizers[name]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            metrics[f"loss_{name}"] = loss.detach()
        return metrics

    # ------------------------------------------------------------------ update
    def sample(self) -> tuple[TensorDictBase, TensorDictBase]:
        """A relabelled distance batch and ``[B, h + 1]`` predictor windows, on the device."""
        device = self.cfg.device
        batch = self.draw(self.distance_rb.sample).to(device)
        h = self.cfg.cem_horizon
        windows = self.draw(lambda: self.predictor_rb.sample().reshape(-1, h + 1)).to(device)
        return batch, windows

    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One distance update and one predictor update."""
        batch, windows = self.sample()
        if self.cfg.impl == "fused":
            out = self.fused_distance(batch, step)
            pout = self.fused_prediction(windows)
        else:
            out, pout = self._update_modules(step, batch, windows)
        success = batch.get(("next", "success")).float().mean()
        return {**out, **pout, **self._baseline_step(), "success_fraction": success}

    def _update_modules(
        self, step: int, batch: TensorDictBase, windows: TensorDictBase
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The reference update through the loss modules."""
        opts = self.optimizers
        update_actor = step % self.cfg.policy_delay == 0
        out = distance_update(
            self.distance_loss, self.updater, opts, batch, update_actor=update_actor
        )
        return out, prediction_update(self.prediction_loss, opts["predictor"], windows)

    # ------------------------------------------------------------------ evaluation
    def test_goals(self) -> TensorDict:
        """The run's test goals (made once, saved in the run folder; :func:`make_test_goals`)."""
        cfg = self.cfg
        noise = None
        if cfg.noise_std is not None:  # the data's random policy (MBOLD: held-out rollouts)
            noise = tuple(cfg.noise_std) * (self.spec.action_dim if len(cfg.noise_std) == 1 else 1)
        return make_test_goals(
            self.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed, eval_steps=cfg.eval_steps,
            eval_envs=cfg.eval_envs, seed=cfg.seed, horizon=cfg.test_goal_horizon,
            noise_std=noise, env_kwargs=cfg.env_kwargs,
        )  # fmt: skip

    @property
    def spec(self) -> Any:
        """The task's spec (dimensions, success threshold)."""
        from torchrl_goalplan.envs import get_task

        return get_task(self.cfg.task)

    def make_policy(self, method: str, env: Any) -> Any:
        """The controller of one evaluated method, for the batched ``env``."""
        from torchrl_goalplan.planners import CallableCost, LastStateMSECost

        cfg, dl = self.cfg, self.distance_loss
        if method in ("actor", "gcbc"):
            return actor_policy(dl if method == "actor" else self.gcbc_loss)
        if method == "random":
            return random_policy(env.action_spec)
        if method == "q_shooting":
            return QShootingPolicy(dl, env.action_spec, cfg.shooting_actions)
        if method == "cem_distance":

            def distance(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
                td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
                return dl.distance(td)  # learned steps-to-goal, MBOLD Eq. 3

            cost = CallableCost(distance)
        elif method == "cem_temporal":
            temporal = self.temporal_loss

            def regressed(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
                td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
                return temporal.distance(td)  # regressed min(steps, maxdist), MBOLD C.2

            cost = CallableCost(regressed)
        else:
            sl = achieved_slice(cfg.task)
            cost = LastStateMSECost(indices=list(range(sl.start, sl.stop)))
        dtype = torch.bfloat16 if cfg.cem_bf16 else None
        return make_cem_planner(self.predictor, cost, env, cfg, autocast_dtype=dtype)

    def evaluate(self) -> list[dict[str, Any]]:
        """Success of every method in ``methods`` on the run's fixed test goals."""
        from torchrl_goalplan.recipes.common import evaluate_on_goals, success_row

        cfg = self.cfg
        goals = self.test_goals()
        nets = [self.distance_loss, self.predictor, self.temporal_loss, self.gcbc_loss]
        nets = [n for n in nets if n is not None]
        for net in nets:
            net.eval()
        rows = []
        try:
            for method in cfg.methods:
                torch.manual_seed(cfg.seed)
                result = evaluate_on_goals(
                    cfg.task,
                    goals,
                    partial(self.make_policy, method),
                    num_envs=cfg.eval_envs,
                    parallel=cfg.env_workers,
                    steps=cfg.eval_steps,
                    seed=cfg.seed,
                    policy_needs_env=True,
                    env_kwargs=cfg.env_kwargs,
                )
                rows.append(success_row(method, result))
            if cfg.heatmap and self.spec.family == "metaworld":
                self.distance_heatmap(goals)
        finally:
            for net in nets:
                net.train()
        return rows

    @torch.no_grad()
    def distance_heatmap(self, goals: TensorDict) -> dict[str, torch.Tensor]:
        """MBOLD's figure 6: the distances as the hand (reach) or object (push) moves.

        The goal is test goal 0; the state is the first dataset state with its achieved-goal
        part (current and previous frame, i.e. at rest) moved to each point of a 41 x 41 x-y
        grid at the goal's height. Panels: the learned distance, the temporal regression when
        trained, and the state MSE. Writes ``distance_heatmap.png`` and ``distance_heatmap.pt``
        (grid, maps, goal) into the run folder.

        Args:
            goals: the test goals.

        Returns:
            The maps, name -> ``(41, 41)`` (rows: y, columns: x).
        """
        cfg, sl = self.cfg, achieved_slice(self.cfg.task)
        goal = goals["desired_goal"][0].to(cfg.device)
        w, n = cfg.heatmap_half_width, 41
        xs = torch.linspace(-w, w, n) + float(goal[0])
        ys = torch.linspace(-w, w, n) + float(goal[1])
        gx, gy = torch.meshgrid(xs, ys, indexing="xy")
        pos = torch.stack([gx, gy, torch.full_like(gx, float(goal[2]))], -1).reshape(-1, 3)
        pos = pos.to(cfg.device)
        obs = self.data["observation"][0].to(cfg.device).expand(pos.shape[0], -1).clone()
        half = self.spec.obs_dim // 2  # Meta-World: [frame t, frame t - 1]
        obs[:, sl] = pos
        obs[:, half + sl.start : half + sl.stop] = pos
        td = TensorDict(observation=obs, desired_goal=goal.expand(pos.shape[0], -1),
                        batch_size=obs.shape[:1])  # fmt: skip
        panels = {"learned distance (CQL-TD3)": self.distance_loss.distance(td)}
        if self.temporal_loss is not None:
            panels["temporal regression"] = self.temporal_loss.distance(td)
        panels["state MSE (x 1e4)"] = 1e4 * (pos - goal).pow(2).mean(-1)
        maps = {k: v.reshape(n, n).cpu() for k, v in panels.items()}
        what = "hand" if sl.start == 0 else "object"
        save_heatmaps(maps, xs, ys, goal.cpu(), what, self.run_dir / "distance_heatmap")
        return maps
