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
(the same CEM scored by the achieved-goal MSE), ``actor`` (the TD3 actor alone), ``q_shooting``
(argmax of ``min_i Q_i`` over 100 uniform actions per step, appendix C.3) and ``random``.

Examples:
    >>> cfg = MBOLDConfig.from_sources(preset="quick")
    >>> cfg.task, cfg.steps, cfg.impl
    ('reach-v3', 3000, 'fused')
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe, TrainConfig

__all__ = [
    "MBOLDConfig",
    "MBOLDRecipe",
    "QShootingPolicy",
    "StandardizedInputs",
    "achieved_slice",
    "make_cem_planner",
]

METHODS = ("cem_distance", "cem_state_mse", "actor", "q_shooting", "random")
# where the achieved goal sits in the Meta-World state (hand xyz for reach, the object otherwise)
ACHIEVED_SLICES = {"reach-v3": (0, 3), "push-v3": (4, 7), "drawer-open-v3": (4, 7)}


def achieved_slice(task: str) -> slice:
    """Indices of the achieved goal inside the flat state of ``task``.

    Examples:
        >>> achieved_slice("push-v3")
        slice(4, 7, None)
    """
    from torchrl_goalplan.envs import get_task

    lo, hi = ACHIEVED_SLICES.get(task, (0, get_task(task).goal_dim))
    return slice(lo, hi)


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
    ) -> None:
        super().__init__()
        self.net = net
        self.relative = relative
        self.goal_slice = goal_slice
        self.default_in_keys = net.default_in_keys
        for name, x in (("obs", observation), ("goal", goal)):
            std = x.std(0)
            self.register_buffer(f"{name}_loc", x.mean(0))
            self.register_buffer(
                f"{name}_scale", torch.where(std > 1e-6, std, torch.ones_like(std))
            )

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, *rest: torch.Tensor):
        """Standardises the state and goal, then calls the wrapped network."""
        s = (observation - self.obs_loc) / self.obs_scale
        g = (goal - self.goal_loc) / self.goal_scale
        if self.relative:
            s = torch.cat([s, (goal - observation[..., self.goal_slice]) / 0.01], -1)
        return self.net(s, g, *rest)


class QShootingPolicy:
    """MBOLD's "Q-function only" random shooting (appendix C.3).

    At every step: ``argmax_a min_i Q_i(s, a, g)`` over ``num_actions`` uniform actions.

    Args:
        loss: the trained :class:`~torchrl_goalplan.objectives.GCDistanceLoss`.
        action_spec: the env's action spec (bounds of the uniform actions).
        num_actions: candidates per step.
    """

    def __init__(self, loss: nn.Module, action_spec: Any, num_actions: int = 100) -> None:
        self.loss = loss
        self.num_actions = num_actions
        a = action_spec.shape[-1]
        self.low = action_spec.space.low.reshape(-1, a)[0]
        self.high = action_spec.space.high.reshape(-1, a)[0]

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        """Writes ``"action"`` for every env of ``td`` (batch ``[B]``)."""
        b, n = td.shape[0], self.num_actions
        cand = td.select("observation", "desired_goal").unsqueeze(1).expand(b, n).clone(False)
        u = torch.rand(b, n, self.low.numel(), device=self.low.device)
        cand["action"] = self.low + (self.high - self.low) * u  # (B, N, A)
        best = self.loss.action_value(cand).argmax(1)
        td["action"] = cand["action"][torch.arange(b), best]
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


@dataclass
class MBOLDConfig(TrainConfig):
    """MBOLD on flat Meta-World states; defaults are MBOLD's where it has one."""

    task: str = "reach-v3"
    "Task id of torchrl_goalplan.envs.make_env (a Meta-World task)."
    dataset_root: str = ""
    "LeRobot dataset folder; collected there if missing ('' -> <run_dir>/dataset)."
    num_episodes: int = 2000
    "Random episodes collected when the dataset does not exist (MBOLD: 10,000)."
    episode_steps: int = 30
    "Steps per collected episode (MBOLD: 30)."
    collect_envs: int = 1
    "Envs stepped together while collecting."
    noise_std: tuple[float, ...] | None = None
    "Std of the correlated-noise collection policy, 1 or action_dim values (None: its default)."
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
    "Lagrangian CQL slack (MBOLD: 3.0)."
    polyak: float = 0.995
    "SoftUpdate eps of the target networks (MBOLD: 0.995)."
    policy_delay: int = 1
    "Actor update every N critic updates (MBOLD's code: 1)."
    geometric_p: float = 0.3
    "p of the geometric future offset of positive goals (MBOLD: 0.3)."
    negative_fraction: float = 0.5
    "Fraction of proprio nearest-neighbour negative goals per batch (MBOLD: 0.5)."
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
    "Evaluated methods: cem_distance, cem_state_mse, actor, q_shooting, random."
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
    cem_beta: float = 0.5
    "Correlated-noise coefficient of the CEM samples."
    shooting_actions: int = 100
    "Uniform actions per step of q_shooting (MBOLD C.3: 100)."

    presets = {
        "quick": {"num_episodes": 200, "steps": 3000, "checkpoint_every": 1000, "num_goals": 20},
        "paper": {"num_episodes": 10000, "steps": 100_000, "checkpoint_every": 5000},
    }

    def validate(self) -> None:
        """Check the fields.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        from torchrl_goalplan.envs import get_task

        try:
            spec = get_task(self.task)
        except (KeyError, ValueError) as err:
            raise ConfigError(f"task: {err}") from None
        if spec.family != "metaworld":
            raise ConfigError(f"task: MBOLD on states runs Meta-World tasks, not {self.task!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ConfigError(f"methods: unknown {bad}; choose from {list(METHODS)}")
        if not 0.0 <= self.negative_fraction <= 1.0:
            raise ConfigError(f"negative_fraction must be in [0, 1], got {self.negative_fraction}")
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
        if self.compile and self.impl != "fused":
            raise ConfigError("compile needs impl: fused (the loss modules do not compile well)")
        self.check_at_least(
            1, "distance_batch_size", "predictor_batch_size", "num_goals", "eval_envs"
        )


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
            self, policy="correlated_noise", policy_kwargs={} if std is None else {"std": std}
        )
        self.setup(data)

    def setup(self, data: TensorDict) -> None:
        """Buffers, networks, losses, optimisers and the update path on a loaded dataset.

        Args:
            data: flat transitions with the keys of
                :func:`~torchrl_goalplan.data.load_lerobot_dataset` (``observation``,
                ``achieved_goal``, ``proprio``, ``action``, ``episode`` and ``("next", ...)``).
        """
        self._build_buffers(data)
        self._build_models(data)

    def _build_buffers(self, data: TensorDict) -> None:
        from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

        from torchrl_goalplan.data import (
            ExactMatchSuccess,
            FutureGeometricGoals,
            GoalRelabelReplayBuffer,
            ProprioNeighborGoals,
        )

        cfg, n = self.cfg, data.shape[0]
        strategies = {FutureGeometricGoals(cfg.geometric_p): 1.0 - cfg.negative_fraction}
        if cfg.negative_fraction > 0:
            strategies[ProprioNeighborGoals(1)] = cfg.negative_fraction
        self.distance_rb = GoalRelabelReplayBuffer(
            strategies,
            success_fn=ExactMatchSuccess(),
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
        obs, goal, sl = data["observation"], data["achieved_goal"], achieved_slice(cfg.task)
        nets = [
            StandardizedInputs(
                cls(obs_dim + goal_dim, goal_dim, act_dim, num_cells=cfg.distance_cells),
                obs,
                goal,
                relative=True,
                goal_slice=sl,
            )
            for cls in (GCStateActor, GCStateQValue)
        ]
        self.distance_loss = GCDistanceLoss(
            make_gc_actor(nets[0]), make_gc_qvalue(nets[1]), gamma=cfg.gamma, cql_tau=cfg.cql_tau
        ).to(cfg.device)
        self.updater = SoftUpdate(self.distance_loss, eps=cfg.polyak)
        half = obs_dim // 2  # Meta-World: [frame t, frame t-1]: velocity features
        self.predictor = ResidualStatePredictor(
            obs_dim,
            act_dim,
            num_cells=cfg.predictor_cells,
            difference_indices=(range(half), range(half, obs_dim)),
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

    # ------------------------------------------------------------------ update
    def sample(self) -> tuple[TensorDictBase, TensorDictBase]:
        """A relabelled distance batch and ``[B, h + 1]`` predictor windows, on the device."""
        device = self.cfg.device
        batch = self.distance_rb.sample().to(device)
        windows = self.predictor_rb.sample().to(device).reshape(-1, self.cfg.cem_horizon + 1)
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
        return {**out, **pout, "success_fraction": success}

    def _update_modules(
        self, step: int, batch: TensorDictBase, windows: TensorDictBase
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The reference update through the loss modules."""
        from torchrl_goalplan.recipes.fused import distance_step

        cfg, opts = self.cfg, self.optimizers
        out = self.distance_loss(batch)
        distance_step(opts, out, update_actor=step % cfg.policy_delay == 0)
        self.updater.step()
        pout = self.prediction_loss(windows)
        opts["predictor"].zero_grad(set_to_none=True)
        pout["loss_prediction"].backward()
        opts["predictor"].step()
        keys = ("loss_actor", "loss_qvalue", "loss_cql", "loss_alpha", "cql_penalty", "alpha")
        metrics = {k: out[k].detach() for k in keys}
        metrics["q_data"] = out["pred_value"].detach().mean()
        return metrics, {
            "loss_prediction": pout["loss_prediction"].detach(),
            "prediction_error_last": pout["error_last"],
        }

    # ------------------------------------------------------------------ evaluation
    def test_goals(self) -> TensorDict:
        """The run's test goals (generated once, saved in the run folder)."""
        from torchrl_goalplan.recipes.common import fixed_test_goals

        cfg = self.cfg
        return fixed_test_goals(self.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed)

    def make_policy(self, method: str, env: Any) -> Any:
        """The controller of one evaluated method, for the batched ``env``."""
        from torchrl_goalplan.planners import CallableCost, LastStateMSECost

        cfg, dl = self.cfg, self.distance_loss
        if method == "actor":
            actor, params = dl.actor_network, dl.actor_network_params

            def policy(td: TensorDictBase) -> TensorDictBase:
                with params.to_module(actor):
                    return actor(td)

            return policy
        if method == "random":

            def random_policy(td: TensorDictBase) -> TensorDictBase:
                td["action"] = env.action_spec.rand()
                return td

            return random_policy
        if method == "q_shooting":
            return QShootingPolicy(dl, env.action_spec, cfg.shooting_actions)
        if method == "cem_distance":

            def distance(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
                td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
                return dl.distance(td)  # learned steps-to-goal, MBOLD Eq. 3

            cost = CallableCost(distance)
        else:
            sl = achieved_slice(cfg.task)
            cost = LastStateMSECost(indices=list(range(sl.start, sl.stop)))
        return make_cem_planner(self.predictor, cost, env, cfg)

    def evaluate(self) -> list[dict[str, Any]]:
        """Success of every method in ``methods`` on the run's fixed test goals."""
        from torchrl_goalplan.recipes.common import evaluate_on_goals, success_row

        cfg = self.cfg
        goals = self.test_goals()
        self.distance_loss.eval()
        self.predictor.eval()
        rows = []
        try:
            for method in cfg.methods:
                torch.manual_seed(cfg.seed)
                result = evaluate_on_goals(
                    cfg.task,
                    goals,
                    partial(self.make_policy, method),
                    num_envs=cfg.eval_envs,
                    steps=cfg.eval_steps,
                    seed=cfg.seed,
                    policy_needs_env=True,
                )
                rows.append(success_row(method, result))
        finally:
            self.distance_loss.train()
            self.predictor.train()
        return rows
