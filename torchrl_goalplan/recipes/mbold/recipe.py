"""The ``mbold`` recipe: MBOLD's distance and predictor training, and its evaluation."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.data import (
    ExactMatchSuccess,
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    ThresholdSuccess,
)
from torchrl_goalplan.envs import get_task
from torchrl_goalplan.modules import (
    GCStateActor,
    GCStateQValue,
    PairMLP,
    StandardizedInputs,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.objectives.temporal_distance import TemporalDistanceLoss
from torchrl_goalplan.planners import (
    CallableCost,
    LastStateMSECost,
    QShootingPolicy,
    actor_policy,
    random_policy,
)
from torchrl_goalplan.recipes.common import adam, recipe_dataset
from torchrl_goalplan.recipes.engine import Recipe
from torchrl_goalplan.recipes.evaluation import EvalSettings, eval_mode, run_test_goals
from torchrl_goalplan.recipes.fused import FusedDistanceUpdate, FusedPredictionUpdate
from torchrl_goalplan.recipes.mbold.config import MBOLDConfig
from torchrl_goalplan.recipes.mbold.goals import achieved_slice, goal_strategies, mbold_goal_kind
from torchrl_goalplan.recipes.mbold.plots import save_heatmaps
from torchrl_goalplan.recipes.mbold.policies import make_cem_planner
from torchrl_goalplan.recipes.mbold.updates import distance_update, prediction_update

__all__ = ["MBOLDRecipe"]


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
        cfg, n = self.cfg, data.shape[0]
        exact = cfg.train_success == "exact"
        self.distance_rb = GoalRelabelReplayBuffer(
            goal_strategies(
                cfg.geometric_p,
                cfg.negative_fraction,
                cfg.random_goal_fraction,
                max_offset=cfg.goal_max_offset or None,
            ),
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
            self.predictor,
            horizon=cfg.cem_horizon,
            error_scale=self.predictor.delta_norm.scale.clone(),
        ).to(cfg.device)
        dl = self.distance_loss
        self.optimizers = {
            "critic": adam(dl.qvalue_network_params.values(True, True), cfg.distance_lr),
            "actor": adam(dl.actor_network_params.values(True, True), cfg.distance_lr),
            "alpha": adam([dl.log_alpha], cfg.alpha_lr),
            "predictor": adam(self.predictor.parameters(), cfg.predictor_lr),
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
        (``FutureUniformGoals``, at most ``goal_max_offset`` steps ahead when it is set), one
        batch per step beside the distance and the predictor.
        """
        cfg, spec = self.cfg, get_task(self.cfg.task)
        self.temporal_loss = self.gcbc_loss = self.pairs_rb = None
        if "cem_temporal" not in cfg.methods and "gcbc" not in cfg.methods:
            return
        self.pairs_rb = GoalRelabelReplayBuffer(
            {FutureUniformGoals(max_offset=self.cfg.goal_max_offset or None): 1.0},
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
        """The run's test goals (made once, saved in the run folder; :func:`mbold_goal_kind`)."""
        cfg = self.cfg
        noise = None
        if cfg.noise_std is not None:  # the data's random policy (MBOLD: held-out rollouts)
            noise = tuple(cfg.noise_std) * (self.spec.action_dim if len(cfg.noise_std) == 1 else 1)
        kind = mbold_goal_kind(
            cfg.task, horizon=cfg.test_goal_horizon, noise_std=noise, env_kwargs=cfg.env_kwargs
        )
        return run_test_goals(
            self.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed, kind=kind,
            horizon=cfg.test_goal_horizon, noise_std=noise, env_kwargs=cfg.env_kwargs,
            check=self.eval_settings(),
        )  # fmt: skip

    @property
    def spec(self) -> Any:
        """The task's spec (dimensions, success threshold)."""
        return get_task(self.cfg.task)

    def make_policy(self, method: str, env: Any) -> Any:
        """The controller of one evaluated method, for the batched ``env``."""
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
        return make_cem_planner(
            self.predictor, cost, env, cfg, init_std=cfg.cem_init_std, autocast_dtype=dtype
        )

    def eval_settings(self) -> EvalSettings:
        """One episode of ``eval_steps`` per test goal, ``eval_envs`` at a time."""
        cfg = self.cfg
        return EvalSettings(
            steps=cfg.eval_steps, num_envs=cfg.eval_envs, seed=cfg.seed,
            parallel=cfg.env_workers, env_kwargs=cfg.env_kwargs,
        )  # fmt: skip

    def eval_modules(self) -> list[nn.Module]:
        """The distance, the predictor, and the temporal regression and GCBC when trained."""
        nets = [self.distance_loss, self.predictor, self.temporal_loss, self.gcbc_loss]
        return [n for n in nets if n is not None]

    def evaluate(self) -> list[dict[str, Any]] | None:
        """Every method on the run's test goals; MBOLD's distance heatmap on Meta-World."""
        rows = super().evaluate()
        if self.cfg.heatmap and self.spec.family == "metaworld":
            with eval_mode(self.eval_modules()):
                self.distance_heatmap(self.test_goals())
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
