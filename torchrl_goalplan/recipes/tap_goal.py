"""TAP in goal-conditioned mode on PointMaze, against GCBC trained on the same data.

The Trajectory Autoencoding Planner (Jiang et al. 2022, "Efficient Planning in a Compact Latent
Action Space", ICLR 2023, arXiv 2208.10291) on a goal-reaching task, set up like the original
code's AntMaze variant: the goal is appended to the state, and plans are scored by the predicted
return of the sparse 0/1 goal reward.

Data: a LeRobot dataset of long episodes driven by a noisy waypoint controller
(:class:`~torchrl_goalplan.data.MazeWaypointPolicy`, D4RL maze2d-style: shortest cell
path to a random target cell, PD control, Gaussian action noise, a new target once reached),
collected by the package's collector (behaviour policy ``maze_waypoint``) in a subprocess when
its folder is missing (:func:`~torchrl_goalplan.recipes.common.load_or_collect`). Chunks of
``horizon`` steps get one hindsight goal each
(:class:`~torchrl_goalplan.data.GoalChunkSampler`: an achieved goal of the chunk's own
future, drawn by ``goal_strategy``, at most ``goal_max_offset`` steps ahead when it is set;
reward 1 when the next achieved goal
is within the task's 0.45 m of it; discounted returns-to-go on that reward); the tokens
``(s ++ g, a, r, R)`` are standardised (states and actions with the data's statistics, rewards
and returns with those of ``stats_chunks`` sampled chunks, since they depend on the goals).

The run is one schedule of training steps:

1. ``vqvae_steps`` steps of the trajectory VQ-VAE
   (:class:`~torchrl_goalplan.objectives.vqvae.TrajectoryVQVAELoss`, action weight 5, plus
   commitment);
2. ``prior_steps`` steps of the latent prior on the frozen VQ-VAE's codes
   (:class:`~torchrl_goalplan.objectives.latent_prior.LatentPriorLoss`);
3. ``bc_steps`` steps of GCBC (:class:`~torchrl_goalplan.objectives.gcsl.GCSLLoss`, a
   deterministic tanh MLP, on single transitions relabelled with the same goal strategy).

Both transformers use AdamW (betas 0.9 / 0.95, weight decay on weight matrices only) and
gradient-norm clipping at 1, as the original code.

Other goal tasks of the task table (e.g. ``FetchPush-v4``) run on a given ``dataset_root``
(a scripted-expert dataset of ``torchrl-goalplan collect``); their test goals are the env's own
(:func:`~torchrl_goalplan.recipes.evaluation.run_test_goals`) and ``TAP-distance`` reads the
task's achieved-goal entries of the decoded states.

Evaluation (``methods``) on fixed test goals, through the engine's evaluation contract
(:mod:`torchrl_goalplan.recipes.evaluation`). PointMaze goals: for each seeded reset, the centre
of a free cell ``goal_min_cells`` to ``goal_max_cells`` cells along the maze from the start cell
(:func:`~torchrl_goalplan.recipes.evaluation.maze_goals`). Methods: ``TAP`` (latent beam search
with ``goal_key``, TAP's return score on the decoded relabelled rewards and returns), ``GCBC``,
and the optional variant ``TAP-distance`` (the score replaced by minus the decoded final
position's distance to the goal, :class:`DecodedDistanceScore`; **not TAP's** score). Every goal
runs once, all in one batch of envs; success = the goal reached at any step within
``eval_max_steps`` (``stop_at_success``: envs at their goal stop asking the planner). Rows:
success rate with its Wilson 95% interval, mean steps to success, planner decisions per second.

Deviations from TAP: model sizes are smaller than TAP's
AntMaze ones (K 512 instead of 8192, 2 layers, beam 32) to fit a 2-core CPU; the chunk is 15
steps (AntMaze: a 16-step sequence); the ``quick`` preset uses discount 0.99 instead of TAP's
0.998 (measured better on this task, docs/tap.md).

Examples:
    >>> cfg = TAPGoalConfig.from_sources(preset="quick")
    >>> cfg.steps, cfg.phases
    (3300, (800, 1300, 3300))
    >>> cfg.dataset_path.name
    'tapgc_data_PointMaze_Medium-v3_50x400_noise0.3_s0'
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_goalplan._deprecation import renamed
from torchrl_goalplan.data.relabel import FutureGeometricGoals, FutureUniformGoals
from torchrl_goalplan.data.relabel.chunks import GoalChunkSampler
from torchrl_goalplan.envs import get_task
from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.objectives.gcsl import GCSLLoss
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
from torchrl_goalplan.objectives.vqvae import TrajectoryVQVAELoss
from torchrl_goalplan.recipes.common import adam, load_or_collect
from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe
from torchrl_goalplan.recipes.evaluation import (
    EvalSettings,
    evaluate_on_goals,
    maze_goals,
    run_test_goals,
)
from torchrl_goalplan.recipes.tap.config import TAPModelConfig
from torchrl_goalplan.recipes.tap.data import fit_statistics, standardizer
from torchrl_goalplan.recipes.tap.models import _clipped_step, build_tap_models, transformer_adamw
from torchrl_goalplan.recipes.tap.planning import NormalizedPlanner, return_score, tap_beam_planner

__all__ = ["DecodedDistanceScore", "TAPGoalConfig", "TAPGoalRecipe"]

METHODS = ("TAP", "TAP-distance", "GCBC")
GOAL_STRATEGIES = ("future_uniform", "future_geometric")
RETURN_MODES = ("first_hit", "cumulative")


# ----------------------------------------------------------------------------------- former names
maze_test_goals = renamed("torchrl_goalplan.recipes.tap_goal.maze_test_goals", maze_goals)


def _evaluate_reach(
    policy: Callable[[TensorDictBase], TensorDictBase],
    task: str,
    goals: TensorDictBase,
    max_steps: int,
    *,
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    """The former ``evaluate_reach``: :func:`evaluate_on_goals` with the recipe's settings."""
    settings = EvalSettings(steps=max_steps, success="any", stop_at_success=True, device=device)
    return evaluate_on_goals(task, goals, policy, settings=settings)


evaluate_reach = renamed("torchrl_goalplan.recipes.tap_goal.evaluate_reach", _evaluate_reach)


# ----------------------------------------------------------------------------------- planning
class DecodedDistanceScore(torch.nn.Module):
    """Variant score (not TAP's): minus the distance of the decoded final position to the goal.

    Reads the planner's decoded trajectory, whose ``"observation"`` (goal removed) and
    ``"goal"`` are standardised; de-standardises both and takes the achieved goal as
    ``observation[..., :goal_dim]`` (PointMaze: the ball's x, y), or the task's
    ``achieved_indices`` when given (``goal_indices``).

    Args:
        stats: ``{obs, goal}_{mean, std}`` of the standardisation.

    Examples:
        >>> stats = {"obs_mean": torch.zeros(4), "obs_std": torch.ones(4),
        ...          "goal_mean": torch.zeros(2), "goal_std": torch.ones(2)}
        >>> traj = TensorDict({"observation": torch.zeros(1, 3, 4),
        ...                    "goal": torch.tensor([[[3.0, 4.0]] * 3])}, [1, 3])
        >>> DecodedDistanceScore(stats)(traj)
        tensor([-5.])
    """

    def __init__(
        self, stats: dict[str, torch.Tensor], goal_indices: Sequence[int] | None = None
    ) -> None:
        super().__init__()
        self.stats = stats
        self.observation_norm = standardizer(stats, "obs")
        self.goal_norm = standardizer(stats, "goal")
        self.goal_indices = None if goal_indices is None else list(goal_indices)

    def forward(self, trajectory: TensorDictBase) -> torch.Tensor:
        """``(M,)`` scores of ``[M, T]`` decoded trajectories."""
        obs = trajectory["observation"][:, -1]
        g = self.goal_norm.loc.numel()
        pos = self.observation_norm.to(obs.device).inverse(obs)
        goal = self.goal_norm.to(obs.device).inverse(trajectory["goal"][:, -1])
        achieved = pos[..., :g] if self.goal_indices is None else pos[..., self.goal_indices]
        return -(achieved - goal).norm(dim=-1)


# ----------------------------------------------------------------------------------- config
@dataclass
class TAPGoalConfig(TAPModelConfig):
    """Goal-conditioned TAP and GCBC on PointMaze; TAP's AntMaze variant, sized for a CPU."""

    task: str = "PointMaze_Medium-v3"
    "Task id of torchrl_goalplan.envs.make_env (PointMaze: waypoint data and maze goals)."
    num_episodes: int = 100
    "Waypoint-controller episodes collected when the dataset does not exist."
    episode_steps: int = 500
    "Steps per collected episode."
    expert_noise: float = 0.3
    "Std of the waypoint controller's Gaussian action noise."
    goal_strategy: Literal["future_uniform", "future_geometric"] = "future_uniform"
    "Hindsight goals of chunks and GCBC transitions: a uniform or geometric future offset."
    geometric_p: float = 0.01
    "Success probability p of future_geometric."
    goal_max_offset: int = 0
    "Hindsight goals at most this many steps after the chunk's (or transition's) first state "
    "(0: up to the episode's end); a short-range controller for waypoints (docs/waypoints.md)."
    discount: float = 0.998
    "Discount of the relabelled returns-to-go and of planning (TAP AntMaze: 0.998)."
    return_mode: Literal["first_hit", "cumulative"] = "first_hit"
    "first_hit: reaching the goal ends the return; cumulative: every visit of the goal counts."
    max_return_steps: int = 0
    "Cap on the steps summed into a return (0: to the episode's end)."
    stats_chunks: int = 20_000
    "Chunks sampled for the reward / return standardisation statistics."
    horizon: int = 15
    "Chunk length T (TAP AntMaze: sequence 16)."
    code_dim: int = 128
    "Code dimension D."
    num_layers: int = 2
    "Blocks of the encoder, the decoder and the prior, each."
    batch_size: int = 256
    "Chunks per VQ-VAE / prior step."
    lr: float = 5e-4
    "AdamW learning rate of the VQ-VAE and the prior."
    vqvae_steps: int = 3000
    "VQ-VAE steps."
    prior_steps: int = 3000
    "Prior steps."
    bc_steps: int = 10_000
    "GCBC steps."
    beam_width: int = 32
    "Beam width (TAP: 64)."
    methods: tuple[str, ...] = ("TAP", "GCBC")
    "Evaluated methods: TAP, TAP-distance (a variant score, not TAP's), GCBC."
    num_goals: int = 50
    "Fixed test goals (one episode each, all in one batch of envs)."
    goal_seed: int = 1000
    "Seed of the test goals' resets."
    goal_min_cells: int = 2
    "A test goal's cell is at least this many cells along the maze from the start cell."
    goal_max_cells: int = 4
    "A test goal's cell is at most this many cells along the maze from the start cell."
    eval_max_steps: int = 200
    "Steps per test episode (success: the goal reached at any step)."
    replan_every: int = 1
    "Actions executed per plan, open loop (TAP: 1, a beam search every step)."

    presets = {
        "quick": {
            "num_episodes": 50,
            "episode_steps": 400,
            "discount": 0.99,
            "num_codes": 64,
            "code_dim": 64,
            "embed_dim": 64,
            "num_layers": 2,
            "num_heads": 2,
            "batch_size": 64,
            "lr": 1e-3,
            "vqvae_steps": 800,
            "prior_steps": 500,
            "bc_steps": 2000,
            "beam_width": 8,
            "expansion": 2,
            "num_goals": 20,
            "eval_max_steps": 150,
            "checkpoint_every": 200,
        },
        # OGBench's navigate tasks (docs/ogbench.md): its datasets (collected beforehand) and
        # protocol (its 5 tasks, 1000-step episodes, success = reached at any step), 10
        # episodes per task instead of 50. Sized for a CPU: a smaller model (64-d, 128 codes)
        # and beam (16 x 4), and a plan executed for 5 of its 15 steps (TAP replans every
        # step: 1000 beam searches per episode are out of a CPU's reach).
        "ogbench": {
            "task": "pointmaze-medium-navigate-v0",
            "episode_steps": 1000,
            "num_codes": 128,
            "code_dim": 64,
            "embed_dim": 64,
            "num_heads": 2,
            "batch_size": 128,
            "vqvae_steps": 2000,
            "prior_steps": 2000,
            "bc_steps": 0,
            "beam_width": 16,
            "expansion": 4,
            "replan_every": 5,
            "methods": ("TAP",),
            "num_goals": 50,
            "eval_max_steps": 1000,
            "log_every": 100,
            "checkpoint_every": 1000,
            "keep_checkpoints": 20,
        },
    }

    @property
    def dataset_path(self) -> Path:
        """The dataset folder (the old script's default, so both share a collection)."""
        default = (
            f"outputs/tapgc_data_{self.task}_{self.num_episodes}x{self.episode_steps}"
            f"_noise{self.expert_noise}_s{self.data_seed}"
        )
        return Path(self.dataset_root or default)

    def validate(self) -> None:
        """Check the fields (and, through the base, set ``steps`` from the schedule).

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        spec = self.check_task("pointmaze", "fetch", "antmaze", "metaworld", "robotics", "ogbench")
        if spec.family != "pointmaze" and not self.dataset_root:
            raise ConfigError(
                f"{self.task}: the recipe collects waypoint-controller data on PointMaze only; "
                "give dataset_root= (e.g. a scripted-expert dataset of `torchrl-goalplan collect`)"
            )
        if self.episode_steps < self.horizon:
            raise ConfigError(f"episode_steps ({self.episode_steps}) < horizon ({self.horizon})")
        self.check_choices("methods", METHODS)
        if self.goal_strategy not in GOAL_STRATEGIES:
            raise ConfigError(f"goal_strategy: {self.goal_strategy!r} not in {GOAL_STRATEGIES}")
        self.check_at_least(0, "goal_max_offset")
        if self.return_mode not in RETURN_MODES:
            raise ConfigError(f"return_mode: {self.return_mode!r} not in {RETURN_MODES}")
        if not 0 < self.goal_min_cells <= self.goal_max_cells:
            raise ConfigError(
                f"need 0 < goal_min_cells ({self.goal_min_cells}) <= goal_max_cells "
                f"({self.goal_max_cells})"
            )
        if self.max_return_steps and self.max_return_steps < self.horizon:
            raise ConfigError(
                f"max_return_steps ({self.max_return_steps}) must be 0 or >= horizon "
                f"({self.horizon})"
            )
        if not 0.0 < self.geometric_p <= 1.0:
            raise ConfigError(f"geometric_p must be in (0, 1], got {self.geometric_p}")
        if self.expert_noise < 0:
            raise ConfigError(f"expert_noise must be >= 0, got {self.expert_noise}")
        self.check_at_least(
            1, "num_episodes", "num_goals", "eval_max_steps", "stats_chunks", "replan_every"
        )
        if self.replan_every > self.plan_horizon:
            raise ConfigError(
                f"replan_every ({self.replan_every}) > plan_horizon ({self.plan_horizon}): a plan "
                "has plan_horizon actions"
            )


# ----------------------------------------------------------------------------------- recipe
class TAPGoalRecipe(Recipe):
    """Goal-conditioned TAP (VQ-VAE, prior, latent beam search) and GCBC on PointMaze.

    Args:
        cfg: the config.
    """

    name = "tap-goal"
    config_cls = TAPGoalConfig

    @property
    def dataset_path(self) -> Path:
        """The config's dataset folder (shared by the runs of one data setting)."""
        return self.cfg.dataset_path

    def build(self) -> None:
        """Load (or collect) the dataset, then :meth:`setup`."""
        cfg = self.cfg
        data = load_or_collect(  # other families need dataset_root (checked by the config)
            cfg.dataset_path,
            task=cfg.task,
            policy="maze_waypoint",
            num_episodes=cfg.num_episodes,
            episode_steps=cfg.episode_steps,
            seed=cfg.data_seed,
            policy_kwargs={"std": cfg.expert_noise},
        )
        self.setup(data)

    def setup(self, data: TensorDict) -> None:
        """The chunk sampler, the statistics, models, losses and optimisers.

        Args:
            data: flat transitions of a goal task (``observation``, ``achieved_goal``,
                ``action``, ``episode``, ``("next", "achieved_goal")``).
        """
        cfg = self.cfg
        torch.set_flush_denormal(True)  # the transformers' tiny activations: ~10x slower otherwise
        max_offset = cfg.goal_max_offset or None
        strategy = (
            FutureUniformGoals(max_offset=max_offset)
            if cfg.goal_strategy == "future_uniform"
            else FutureGeometricGoals(cfg.geometric_p, max_offset=max_offset)
        )
        self.sampler = GoalChunkSampler(
            data,
            cfg.horizon,
            strategy,
            success_threshold=get_task(cfg.task).success_threshold,
            discount=cfg.discount,
            return_mode=cfg.return_mode,
            max_return_steps=cfg.max_return_steps or None,
        )
        obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
        goal_dim = self.sampler.goal_dim
        # states and actions: the data's statistics; relabelled rewards and returns: those of
        # sampled chunks (they depend on the goal distribution)
        probe = self.sampler.sample(cfg.stats_chunks)
        self._set_stats(
            fit_statistics(
                {
                    "obs": data["observation"],
                    "goal": data["achieved_goal"],
                    "act": data["action"],
                    "rew": probe["next", "reward"].reshape(-1, 1),
                    "rtg": probe["return_to_go"].reshape(-1, 1),
                }
            )
        )
        del probe
        self.vqvae, self.prior = build_tap_models(obs_dim + goal_dim, act_dim, cfg)
        self.gcbc = GCActor(obs_dim, goal_dim, act_dim, num_cells=(cfg.bc_cells, cfg.bc_cells))
        self.gcbc.fit_normalization(data["observation"], data["achieved_goal"])
        # networks before losses: a loss's .to() leaves the network's own buffers behind
        for net in (self.vqvae, self.prior, self.gcbc):
            net.to(cfg.device)
        self.vq_loss = TrajectoryVQVAELoss(self.vqvae, action_weight=cfg.action_weight)
        self.prior_loss = LatentPriorLoss(self.prior, self.vqvae)
        self.gcbc_loss = GCSLLoss(self.gcbc)  # goal "desired_goal", MSE on the action
        for module in (self.vq_loss, self.prior_loss, self.gcbc_loss):
            module.to(cfg.device)
        self.optimizers = {
            "vqvae": transformer_adamw(self.vqvae, cfg.lr, cfg.weight_decay),
            "prior": transformer_adamw(self.prior, cfg.lr, cfg.weight_decay),
            "gcbc": adam(self.gcbc.parameters(), cfg.bc_lr),
        }
        self.modules = {"vqvae": self.vqvae, "prior": self.prior, "gcbc": self.gcbc}

    def _set_stats(self, stats: dict[str, torch.Tensor]) -> None:
        self.stats = stats
        self._state_mean = torch.cat([stats["obs_mean"], stats["goal_mean"]])
        self._state_std = torch.cat([stats["obs_std"], stats["goal_std"]])

    def state_dict(self) -> dict[str, Any]:
        """Modules, optimisers and the standardisation statistics."""
        return {**super().state_dict(), "stats": dict(self.stats)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (the models were trained on its statistics)."""
        super().load_state_dict(state)
        self._set_stats(dict(state["stats"]))

    def chunk_batch(self, batch_size: int) -> TensorDict:
        """Standardised ``[B, T]`` chunks ``(s ++ g, a, r, R)`` with hindsight goals."""
        st = self.stats
        c = self.sampler.sample(batch_size)
        return TensorDict(
            {
                "observation": (c["observation"] - self._state_mean) / self._state_std,
                "action": (c["action"] - st["act_mean"]) / st["act_std"],
                ("next", "reward"): (c["next", "reward"] - st["rew_mean"]) / st["rew_std"],
                "return_to_go": (c["return_to_go"] - st["rtg_mean"]) / st["rtg_std"],
            },
            batch_size=c.batch_size,
        ).to(self.cfg.device)

    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One step of the phase ``step`` falls in (VQ-VAE, prior or GCBC)."""
        cfg = self.cfg
        prior_start, bc_start, _ = cfg.phases
        if step < prior_start:
            self.vqvae.train()
            out = self.vq_loss(self.draw(lambda: self.chunk_batch(cfg.batch_size)))
            recon = sum(v for k, v in out.items() if k.startswith("loss_reconstruction"))
            _clipped_step(self.optimizers["vqvae"], recon + out["loss_commitment"], self.vqvae)
            return {
                "vqvae/recon": recon.detach(),
                "vqvae/commit": out["loss_commitment"].detach(),
                "vqvae/usage": torch.as_tensor(out["codebook_usage"]).float(),
                "vqvae/perplexity": torch.as_tensor(out["codebook_perplexity"]).float(),
            }
        if step < bc_start:
            self.prior_loss.train()
            out = self.prior_loss(self.draw(lambda: self.chunk_batch(cfg.batch_size)))
            _clipped_step(self.optimizers["prior"], out["loss_prior"], self.prior)
            return {
                "prior/loss": out["loss_prior"].detach(),
                "prior/accuracy": torch.as_tensor(out["prior_accuracy"]).float(),
            }
        self.gcbc.train()
        batch = self.draw(lambda: self.sampler.sample_transitions(cfg.bc_batch_size))
        batch = batch.to(cfg.device)
        loss = self.gcbc_loss(batch)["loss_actor"]
        opt = self.optimizers["gcbc"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return {"gcbc/loss": loss.detach()}

    def test_goals(self) -> TensorDict:
        """The run's test goals, loaded from the run folder, drawn and saved the first time.

        PointMaze: goals ``goal_min_cells``-``goal_max_cells`` cells along the maze
        (:func:`~torchrl_goalplan.recipes.evaluation.maze_goals`); the task's own elsewhere.
        """
        cfg = self.cfg
        maze = get_task(cfg.task).family == "pointmaze"
        return run_test_goals(
            self.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed, kind="maze" if maze else "auto",
            cells=(cfg.goal_min_cells, cfg.goal_max_cells),
        )  # fmt: skip

    def make_planner(self, method: str, score: Any = None) -> NormalizedPlanner:
        """The planner of ``TAP`` or ``TAP-distance``, as a policy on raw observations and goals.

        Args:
            method: ``TAP`` (TAP's return score) or ``TAP-distance``
                (:class:`DecodedDistanceScore`).
            score: another score of the standardised decoded trajectories (e.g.
                :class:`~torchrl_goalplan.recipes.crossbreed.DecodedCostScore` of a learned
                distance); overrides ``method``'s.

        Returns:
            The planner policy.
        """
        if score is not None:
            pass
        elif method == "TAP-distance":
            score = DecodedDistanceScore(self.stats, get_task(self.cfg.task).achieved_indices)
        else:
            score = return_score(self.cfg.discount, self.stats)
        planner = tap_beam_planner(
            "TAP", self.vqvae, self.prior, self.cfg, score, goal_key="desired_goal"
        )
        return NormalizedPlanner(
            planner,
            self.stats,
            -1.0,
            1.0,
            goal_key="desired_goal",
            replan_every=self.cfg.replan_every,
        )

    def eval_settings(self) -> EvalSettings:
        """Every goal in one batch of envs, success = reached at any step.

        Envs that reached their goal stop asking the policy (zero actions) and the batch ends
        when all have.
        """
        cfg = self.cfg
        return EvalSettings(
            steps=cfg.eval_max_steps, seed=cfg.seed, success="any", stop_at_success=True,
            device=cfg.device,
        )  # fmt: skip

    def make_policy(self, method: str, env: Any) -> Any:
        """``GCBC``: the actor; ``TAP`` / ``TAP-distance``: :meth:`make_planner`."""
        return self.gcbc if method == "GCBC" else self.make_planner(method)

    def results_table(self, rows: Sequence[dict[str, Any]]) -> str:
        """Rows of :meth:`evaluate` as a markdown table, under a line naming the setting."""
        cfg = self.cfg
        spec = get_task(cfg.task)
        where = (  # PointMaze goals are drawn by cell distance; other tasks use their own
            f"{cfg.goal_min_cells}-{cfg.goal_max_cells} cells away"
            if spec.family == "pointmaze"
            else f"({spec.test_goal_method})"
        )
        lines = [
            f"{cfg.task}: {cfg.num_goals} test goals {where}, at most {cfg.eval_max_steps} "
            f"steps; discount {cfg.discount}, beam {cfg.beam_width} x {cfg.expansion}, plan "
            f"horizon {cfg.plan_horizon}",
            "",
            "| method | goals | success rate | Wilson 95% CI | mean steps to success "
            "| decisions/s |",
            "|---|---|---|---|---|---|",
        ]
        for r in rows:
            steps = r["mean_steps_to_success"]
            lines.append(
                f"| {r['method']} | {r['episodes']} | {r['success_rate']:.2f} ({r['successes']}) "
                f"| [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}] | "
                f"{'-' if steps is None else f'{steps:.0f}'} | {r['decisions_per_s']:.1f} |"
            )
        return "\n".join(lines)
