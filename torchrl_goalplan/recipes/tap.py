"""TAP on a gymnasium MuJoCo reward task: trajectory VQ-VAE, latent prior, BC, beam search.

The Trajectory Autoencoding Planner (Jiang et al., "Efficient Planning in a Compact Latent
Action Space", ICLR 2023, arXiv 2208.10291). The run is one schedule of training steps:

1. ``vqvae_steps`` steps of :class:`~torchrl_goalplan.objectives.vqvae.TrajectoryVQVAELoss`
   (reconstruction of the standardised tokens ``(s, a, r, R)`` of 24-step chunks, action weight
   5, plus commitment) on :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE`;
2. ``prior_steps`` steps of :class:`~torchrl_goalplan.objectives.latent_prior.LatentPriorLoss`
   (cross-entropy of the transformer prior on the frozen VQ-VAE's codes);
3. ``bc_steps`` steps of a behaviour-cloning baseline
   (:class:`~torchrl_goalplan.objectives.GCSLLoss` with ``goal_key=None``).

Both transformers use AdamW (betas 0.9 / 0.95, weight decay 0.1 on weight matrices only) and
gradient-norm clipping at 1, as the original code. The data is a LeRobot dataset of mixed
quality: the replay of a short TorchRL SAC run plus random episodes
(:mod:`torchrl_goalplan.data.reward_tasks`, made in a subprocess when missing); returns-to-go
use the termination penalty -100 of the original locomotion configs, and chunks may run past a
terminal step into an absorbing padding (:class:`ChunkSampler`).

Evaluation (``methods``): ``TAP`` (latent beam search, beam 64 x expansion 4, horizon 15,
probability threshold 0.05 with weight 500), the ablations ``TAP-prior-shooting``,
``TAP-uniform`` and ``TAP-no-OOD``, and ``BC``; each for ``eval_episodes`` episodes run as one
batch of envs; the return's mean, std and 95% interval.

Examples:
    >>> cfg = TAPConfig.from_sources(preset="quick")
    >>> cfg.steps == cfg.vqvae_steps + cfg.prior_steps + cfg.bc_steps
    True
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import Recipe, TrainConfig

__all__ = [
    "ChunkSampler",
    "add_return_tokens",
    "NormalizedPlanner",
    "TAPConfig",
    "TAPModelConfig",
    "TAPRecipe",
    "build_tap_models",
    "make_tap_planner",
    "return_score",
    "rollout_returns",
    "tap_beam_planner",
    "transformer_adamw",
]

METHODS = ("TAP", "TAP-prior-shooting", "TAP-uniform", "TAP-no-OOD", "BC")


class ChunkSampler:
    """Samples standardised ``[B, T]`` trajectory chunks from a flat transition dataset.

    A chunk starts at any step whose next ``T - 1`` steps are in the same episode; in an episode
    that ended by termination it may also run past the last step, into an absorbing padding
    (terminal next state repeated, zero action, reward and return-to-go), which shows the model
    what termination looks like, as the original code's padded sequences do. Episodes cut by
    the time limit are never padded (their future is unknown). One gather per batch.

    Args:
        data: flat transitions with ``observation``, ``action``, ``reward_tok``,
            ``return_to_go``, ``episode`` and ``("next", "observation" / "terminated")``.
        horizon: chunk length ``T``.
        stats: ``{obs, act, rew, rtg}_{mean, std}`` of the standardisation.

    Raises:
        ValueError: if no chunk of ``horizon`` steps fits in the data.

    Examples:
        >>> n = 10
        >>> data = TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 2),
        ...     "reward_tok": torch.randn(n, 1), "return_to_go": torch.randn(n, 1),
        ...     "episode": torch.zeros(n, dtype=torch.long),
        ...     "next": {"observation": torch.randn(n, 3),
        ...              "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])
        >>> stats = {f"{k}_{s}": torch.zeros(1) if s == "mean" else torch.ones(1)
        ...          for k in ("obs", "act", "rew", "rtg") for s in ("mean", "std")}
        >>> ChunkSampler(data, 4, stats).sample(5).shape
        torch.Size([5, 4])
    """

    def __init__(self, data: TensorDictBase, horizon: int, stats: dict[str, torch.Tensor]):
        n = data.shape[0]
        episode = data["episode"]
        idx = torch.arange(n)
        new = torch.ones(n, dtype=torch.bool)
        new[1:] = episode[1:] != episode[:-1]
        seg = new.long().cumsum(0) - 1
        ends = torch.zeros(int(seg[-1]) + 1, dtype=torch.long).scatter_reduce_(
            0, seg, idx, reduce="amax", include_self=False
        )
        self.end = ends[seg]  # (N,) last index of each step's episode
        terminal = data["next", "terminated"].reshape(-1)[self.end]  # episode ended terminally
        self.starts = idx[(idx + horizon - 1 <= self.end) | terminal]
        if self.starts.numel() == 0:
            raise ValueError(f"no chunk of {horizon} steps fits in the dataset")
        self.horizon = horizon

        def norm(x: torch.Tensor, key: str) -> torch.Tensor:
            return (x - stats[key + "_mean"]) / stats[key + "_std"]

        self.obs = norm(data["observation"], "obs")
        self.act = norm(data["action"], "act")
        self.rew = norm(data["reward_tok"], "rew")
        self.rtg = norm(data["return_to_go"], "rtg")
        self.pad_obs = norm(data["next", "observation"], "obs")[self.end]  # (N, S)
        self.pad_act = norm(torch.zeros_like(data["action"][:1]), "act")
        self.pad_rew = norm(torch.zeros(1, 1), "rew")
        self.pad_rtg = norm(torch.zeros(1, 1), "rtg")

    def sample(self, batch_size: int) -> TensorDict:
        """Standardised ``[B, T]`` chunks: ``observation``, ``action``, reward, return-to-go."""
        s = self.starts[torch.randint(0, self.starts.numel(), (batch_size,))]
        idx = s[:, None] + torch.arange(self.horizon)  # (B, T)
        end = self.end[s][:, None]
        pad = (idx > end)[..., None]  # (B, T, 1)
        idx = torch.minimum(idx, end)
        return TensorDict(
            {
                "observation": torch.where(pad, self.pad_obs[idx], self.obs[idx]),
                "action": torch.where(pad, self.pad_act, self.act[idx]),
                ("next", "reward"): torch.where(pad, self.pad_rew, self.rew[idx]),
                "return_to_go": torch.where(pad, self.pad_rtg, self.rtg[idx]),
            },
            batch_size=[batch_size, self.horizon],
        )


class NormalizedPlanner(TensorDictModuleBase):
    """A latent planner as a TorchRL policy on raw observations (and goals).

    Standardises ``"observation"`` (and, with ``goal_key``, the goal) with the dataset
    statistics, plans (a goal-conditioned planner appends the goal to the observation), and
    writes the first planned action, de-standardised and clipped to ``[low, high]``.

    Args:
        planner: a :class:`~torchrl_goalplan.planners.latent_beam.LatentBeamPlanner` (built with
            a ``goal_key`` when this one has one).
        stats: the standardisation statistics (``obs_mean`` ... ``act_std``; ``goal_mean`` and
            ``goal_std`` with ``goal_key``).
        low: lower action bound.
        high: upper action bound.
        goal_key: the goal's key (``None``: a reward task, no goal).
        replan_every: actions executed per plan. ``1`` (default, TAP's) plans at every call;
            ``k > 1`` plans at every ``k``-th call and executes the plan's next actions in
            between (open loop, for long episodes where a beam search per step is too dear).
            The envs must then come in the same order at every call (one synchronous batch,
            as :func:`~torchrl_goalplan.recipes.tap_goal.evaluate_reach` steps them); an
            ``"is_init"`` entry that is true anywhere (a reset) or :meth:`reset` starts new
            plans.
    """

    def __init__(
        self,
        planner: Any,
        stats: dict[str, torch.Tensor],
        low: torch.Tensor | float,
        high: torch.Tensor | float,
        goal_key: str | None = None,
        replan_every: int = 1,
    ) -> None:
        super().__init__()
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        self.planner = planner
        self.stats = stats
        self.low, self.high = low, high
        self.goal_key = goal_key
        self.replan_every = int(replan_every)
        self.in_keys = ["observation"] + ([goal_key] if goal_key is not None else [])
        self.out_keys = ["action"]
        self.reset()

    def reset(self) -> None:
        """Forget the current plans (the next call plans again)."""
        self._plan: torch.Tensor | None = None
        self._age = 0  # actions of the current plan executed
        self._calls = 0  # calls since the reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plans for every env of ``tensordict`` (or executes the current plans' next actions).

        Raises:
            ValueError: with ``replan_every > 1``, if the batch changed size within a plan.
        """
        obs = tensordict["observation"]
        replan = self._plan is None or self._age >= self.replan_every
        if not replan:  # a reset env (TorchRL's InitTracker) replans at once
            fresh = tensordict.get("is_init", None)
            replan = fresh is not None and bool(fresh.any())
        if not replan and self._plan.shape[:-2] != obs.shape[:-1]:
            raise ValueError(
                f"replan_every={self.replan_every}: the batch changed from "
                f"{tuple(self._plan.shape[:-2])} to {tuple(obs.shape[:-1])} within a plan"
            )
        if replan:
            st = {key: v.to(obs.device) for key, v in self.stats.items()}
            obs = (obs - st["obs_mean"]) / st["obs_std"]
            goal = None
            if self.goal_key is not None:
                goal = (tensordict[self.goal_key] - st["goal_mean"]) / st["goal_std"]
            out = self.planner.plan(obs, goal)
            actions = out["action"].unsqueeze(-2)  # the first action as the planner projects it
            if self.replan_every > 1:  # then the plan's next ones
                rest = out["trajectory", "action"][..., 1 : self.replan_every, :]
                actions = torch.cat([actions, rest], -2)
            actions = actions * st["act_std"] + st["act_mean"]
            self._plan = actions.clamp(self.low, self.high)
            self._age = 0
        step = min(self._age, self._plan.shape[-2] - 1)  # a plan shorter than replan_every
        self._age += 1
        self._calls += 1
        tensordict.set("action", self._plan[..., step, :])
        return tensordict


def transformer_adamw(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with weight decay on weight matrices only (not biases, norms, embeddings).

    The original code's per-parameter groups, betas ``(0.9, 0.95)``.

    Args:
        model: the transformer.
        lr: learning rate.
        weight_decay: decay of the weight matrices.

    Returns:
        The optimiser (fused where torch has it for the parameters' device).

    Examples:
        >>> opt = transformer_adamw(torch.nn.Linear(3, 2), 1e-3, 0.1)
        >>> [g["weight_decay"] for g in opt.param_groups]
        [0.1, 0.0]
    """
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        is_matrix = p.dim() >= 2 and "pos_emb" not in name and "tok_emb" not in name
        (decay if is_matrix else no_decay).append(p)
    groups = [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + no_decay)
    return torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.95), fused=fused or None)


def add_return_tokens(data: TensorDictBase, discount: float, termination_penalty: float) -> None:
    """Write TAP's reward and return tokens into ``data`` (in place).

    ``return_to_go``: the discounted return of every step, with ``termination_penalty`` added
    to terminal rewards (TAP's locomotion configs: -100); ``reward_tok``: the reward with that
    penalty.

    Args:
        data: flat transitions (``episode``, ``("next", "reward" / "terminated")``).
        discount: the discount of the returns.
        termination_penalty: added to the reward of terminal transitions.
    """
    from torchrl_goalplan.objectives.vqvae import compute_returns_to_go

    terminated, reward = data["next", "terminated"], data["next", "reward"]
    data["return_to_go"] = compute_returns_to_go(
        reward,
        data["episode"],
        discount,
        terminated=terminated,
        termination_penalty=termination_penalty,
    )
    data["reward_tok"] = reward + termination_penalty * terminated.to(reward.dtype)


def build_tap_models(state_dim: int, action_dim: int, cfg: Any) -> tuple[Any, Any]:
    """TAP's trajectory VQ-VAE and its latent prior, sized by ``cfg``.

    Args:
        state_dim: size of the conditioning state (goal-conditioned TAP: state and goal).
        action_dim: size of the action.
        cfg: any object with ``horizon``, ``latent_step``, ``num_codes``, ``code_dim``,
            ``embed_dim``, ``num_layers``, ``num_heads`` and ``dropout`` (a :class:`TAPConfig`).

    Returns:
        ``(vqvae, prior)``: :class:`~torchrl_goalplan.modules.trajectory_vqvae.TrajectoryVQVAE`
        and :class:`~torchrl_goalplan.modules.latent_prior.LatentPrior` over its codes.

    Examples:
        >>> cfg = TAPConfig.from_sources(preset="quick")
        >>> vqvae, prior = build_tap_models(11, 3, cfg)
        >>> vqvae.num_latents
        8
    """
    from torchrl_goalplan.modules.latent_prior import LatentPrior
    from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE

    size = dict(embed_dim=cfg.embed_dim, num_layers=cfg.num_layers, num_heads=cfg.num_heads)
    vqvae = TrajectoryVQVAE(
        state_dim,
        action_dim,
        horizon=cfg.horizon,
        latent_step=cfg.latent_step,
        num_codes=cfg.num_codes,
        code_dim=cfg.code_dim,
        dropout=cfg.dropout,
        **size,
    )
    prior = LatentPrior(
        state_dim, cfg.num_codes, max_codes=vqvae.num_latents, dropout=cfg.dropout, **size
    )
    return vqvae, prior


@dataclass
class TAPModelConfig(TrainConfig):
    """The fields TAP's recipes share: data seed, the VQ-VAE, the prior, BC and the planner.

    Defaults are the original code's locomotion ones where it has one. The schedule is
    ``vqvae_steps``, then ``prior_steps``, then ``bc_steps``; ``steps`` is derived from it.
    """

    steps: int = 0
    "Set from the schedule: vqvae_steps + prior_steps + bc_steps."
    checkpoint_every: int = 500
    "Steps between checkpoints (and one at the end); a multiple of log_every."
    log_every: int = 50
    "Steps between logger writes; each write holds the mean over those steps."
    dataset_root: str = ""
    "LeRobot dataset folder, made if missing ('' -> under outputs/, named by the data settings)."
    data_seed: int = 0
    "Seed of the dataset's collection (training and evaluation use seed)."
    discount: float = 0.99
    "Returns-to-go and planning discount (TAP: 0.99)."
    horizon: int = 24
    "Chunk length T (TAP: 24)."
    latent_step: int = 3
    "Steps per code L (TAP: 3)."
    num_codes: int = 512
    "Codebook size K (TAP: 512)."
    code_dim: int = 512
    "Code dimension D (TAP: 512)."
    embed_dim: int = 128
    "Transformer width (TAP: 128)."
    num_layers: int = 4
    "Blocks of the encoder, the decoder and the prior, each (TAP: 4)."
    num_heads: int = 4
    "Attention heads (TAP: 4)."
    dropout: float = 0.1
    "Dropout of the transformers."
    action_weight: float = 5.0
    "Action reconstruction weight (TAP: 5)."
    batch_size: int = 512
    "Chunks per VQ-VAE / prior step (TAP: 512)."
    lr: float = 2e-4
    "AdamW learning rate (TAP: 2e-4)."
    weight_decay: float = 0.1
    "AdamW weight decay of the weight matrices."
    vqvae_steps: int = 20_000
    "VQ-VAE steps."
    prior_steps: int = 20_000
    "Prior steps."
    bc_steps: int = 20_000
    "Behaviour-cloning steps."
    bc_batch_size: int = 256
    "Transitions per BC step."
    bc_lr: float = 3e-4
    "Adam lr of BC."
    bc_cells: int = 256
    "Hidden width of the BC actor (2 layers)."
    plan_horizon: int = 15
    "Planning horizon in steps (TAP: 15 = 5 codes)."
    beam_width: int = 64
    "Beam width (TAP: 64)."
    expansion: int = 4
    "Expansion factor per code (TAP: 4)."
    prob_threshold: float = 0.05
    "Probability threshold of the out-of-distribution penalty beta (TAP: 0.05)."
    prob_weight: float = 500.0
    "Weight alpha of the penalty (TAP: 500)."

    @property
    def phases(self) -> tuple[int, int, int]:
        """Steps where the prior starts, where behaviour cloning starts, and the total."""
        prior = self.vqvae_steps
        bc = prior + self.prior_steps
        return prior, bc, bc + self.bc_steps

    def validate(self) -> None:
        """Check the shared fields and set ``steps`` from the schedule.

        Raises:
            ConfigError: naming the field.
        """
        self.steps = self.phases[2]
        super().validate()
        if self.horizon % self.latent_step or self.plan_horizon % self.latent_step:
            raise ConfigError(
                f"horizon ({self.horizon}) and plan_horizon ({self.plan_horizon}) must be "
                f"multiples of latent_step ({self.latent_step})"
            )
        if self.plan_horizon > self.horizon:
            raise ConfigError(f"plan_horizon ({self.plan_horizon}) > horizon ({self.horizon})")
        if not 0.0 <= self.discount <= 1.0:
            raise ConfigError(f"discount must be in [0, 1], got {self.discount}")
        for name in ("lr", "bc_lr"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        self.check_at_least(1, "batch_size", "bc_batch_size", "bc_cells", "beam_width", "expansion")
        self.check_at_least(0, "vqvae_steps", "prior_steps", "bc_steps")


@dataclass
class TAPConfig(TAPModelConfig):
    """TAP on a gymnasium MuJoCo reward task; defaults are the original code's where it has one."""

    task: str = "Hopper-v5"
    "Gymnasium MuJoCo reward task (torchrl_goalplan.data.reward_tasks)."
    sac_steps: int = 30_000
    "Env steps of the SAC run whose whole replay is kept."
    sac_init_random_steps: int = 5_000
    "Random warm-up steps of SAC."
    random_episodes: int = 100
    "Uniformly random episodes added to the replay."
    termination_penalty: float = -100.0
    "Added to terminal rewards (TAP's locomotion configs: -100)."
    no_ood_threshold: float = 1e-5
    "Probability threshold of the TAP-no-OOD ablation (paper: 1e-5)."
    methods: tuple[str, ...] = ("TAP", "BC")
    "Evaluated methods: TAP, TAP-prior-shooting, TAP-uniform, TAP-no-OOD, BC."
    eval_episodes: int = 10
    "Episodes per method, run as one batch of envs."
    eval_max_steps: int = 1000
    "Cap on the episode length (the env's limit is 1000)."
    eval_seed: int = 1000
    "Seed of the evaluation envs."
    train_bf16: bool = False
    "bfloat16 autocast for the VQ-VAE and prior updates (not TAP's; parameters stay float32)."
    bf16: bool = False
    "Plan under bfloat16 autocast (faster only with native bfloat16 matmuls: GPUs, AMX CPUs)."

    presets = {
        "quick": {
            "sac_steps": 3000,
            "sac_init_random_steps": 1000,
            "random_episodes": 20,
            "num_codes": 64,
            "code_dim": 32,
            "embed_dim": 32,
            "num_layers": 2,
            "num_heads": 2,
            "batch_size": 64,
            "lr": 1e-3,
            "vqvae_steps": 400,
            "prior_steps": 300,
            "bc_steps": 500,
            "beam_width": 16,
            "expansion": 4,
            "eval_episodes": 4,
            "eval_max_steps": 150,
            "checkpoint_every": 200,
        },
    }

    @property
    def dataset_path(self) -> Path:
        """The dataset folder."""
        default = (
            f"outputs/tap_{self.task}_sac{self.sac_steps}_random{self.random_episodes}"
            f"_s{self.data_seed}"
        )
        return Path(self.dataset_root or default)

    def validate(self) -> None:
        """Check the fields (and, through the base, set ``steps`` from the schedule).

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        self.check_choices("methods", METHODS, allow_empty=True)
        self.check_at_least(1, "eval_episodes")


class TAPRecipe(Recipe):
    """TAP's VQ-VAE, prior and BC baseline, and the latent beam-search planner it evaluates.

    Args:
        cfg: the config.
    """

    name = "tap"
    config_cls = TAPConfig

    def build(self) -> None:
        """Load (or make) the dataset, then :meth:`setup`."""
        import subprocess
        import sys

        from torchrl_goalplan.data import load_lerobot_dataset, read_sidecar

        cfg = self.cfg
        root = cfg.dataset_path
        if not root.exists():  # in a subprocess: torch runs slower after MuJoCo (docs/tap.md)
            cmd = [
                sys.executable, "-m", "torchrl_goalplan.cli", "reward-data", "--env", cfg.task,
                "--root", str(root), "--sac-steps", str(cfg.sac_steps), "--init-random-steps",
                str(cfg.sac_init_random_steps), "--random-episodes", str(cfg.random_episodes),
                "--seed", str(cfg.data_seed),
            ]  # fmt: skip
            result = subprocess.run(cmd, capture_output=True, text=True)
            if result.returncode:
                raise RuntimeError(f"making the dataset failed ({' '.join(cmd)}):\n"
                                   f"{result.stderr[-2000:]}")  # fmt: skip
        if (read_sidecar(root) or {}).get("complete") is False:
            raise RuntimeError(f"{root} is an interrupted collection; remove it or pick another")
        self.setup(load_lerobot_dataset(root))

    def setup(self, data: TensorDict) -> None:
        """Tokens, statistics, the chunk sampler, models, losses and optimisers.

        Args:
            data: flat transitions of a reward task (``observation``, ``action``, ``episode``,
                ``step``, ``("next", "reward" / "terminated" / "observation")``).
        """
        from torchrl_goalplan.modules.gc_actor import GCActor
        from torchrl_goalplan.objectives.gcsl import GCSLLoss
        from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
        from torchrl_goalplan.objectives.vqvae import TrajectoryVQVAELoss
        from torchrl_goalplan.recipes.common import adam

        cfg = self.cfg
        torch.set_flush_denormal(True)  # the transformers' tiny activations: ~10x slower otherwise
        add_return_tokens(data, cfg.discount, cfg.termination_penalty)
        reward = data["next", "reward"]
        ep_ids = data["episode"] - data["episode"].min()
        self.dataset_returns = torch.zeros(int(ep_ids.max()) + 1).index_add_(
            0, ep_ids, reward[:, 0]
        )
        self.stats = {}
        for key, value in (
            ("obs", data["observation"]),
            ("act", data["action"]),
            ("rew", data["reward_tok"]),
            ("rtg", data["return_to_go"]),
        ):
            self.stats[key + "_mean"] = value.mean(0)
            self.stats[key + "_std"] = value.std(0).clamp_min(1e-6)
        obs_dim, act_dim = data["observation"].shape[-1], data["action"].shape[-1]
        self.sampler = ChunkSampler(data, cfg.horizon, self.stats)
        self.transitions = data.select("observation", "action")
        self.vqvae, self.prior = build_tap_models(obs_dim, act_dim, cfg)
        self.bc_actor = GCActor(obs_dim, 0, act_dim, num_cells=(cfg.bc_cells, cfg.bc_cells))
        self.bc_actor.fit_normalization(data["observation"])
        # networks before losses: a loss's .to() leaves the network's own buffers behind
        for net in (self.vqvae, self.prior, self.bc_actor):
            net.to(cfg.device)
        self.vq_loss = TrajectoryVQVAELoss(self.vqvae, action_weight=cfg.action_weight)
        self.prior_loss = LatentPriorLoss(self.prior, self.vqvae)
        self.bc_loss = GCSLLoss(self.bc_actor, goal_key=None)
        for module in (self.vq_loss, self.prior_loss, self.bc_loss):
            module.to(cfg.device)
        self.optimizers = {
            "vqvae": transformer_adamw(self.vqvae, cfg.lr, cfg.weight_decay),
            "prior": transformer_adamw(self.prior, cfg.lr, cfg.weight_decay),
            "bc": adam(self.bc_actor.parameters(), cfg.bc_lr),
        }
        self.modules = {"vqvae": self.vqvae, "prior": self.prior, "bc": self.bc_actor}

    def update(self, step: int) -> dict[str, torch.Tensor]:
        """One step of the phase ``step`` falls in (VQ-VAE, prior or BC)."""
        cfg = self.cfg
        prior_start, bc_start, _ = cfg.phases
        if step < prior_start:
            self.vqvae.train()
            with self._autocast():
                batch = self.draw(lambda: self.sampler.sample(cfg.batch_size))
                out = self.vq_loss(batch.to(cfg.device))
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
            with self._autocast():
                batch = self.draw(lambda: self.sampler.sample(cfg.batch_size))
                out = self.prior_loss(batch.to(cfg.device))
            _clipped_step(self.optimizers["prior"], out["loss_prior"], self.prior)
            return {
                "prior/loss": out["loss_prior"].detach(),
                "prior/accuracy": torch.as_tensor(out["prior_accuracy"]).float(),
            }
        self.bc_actor.train()
        n = self.transitions.shape[0]
        idx = self.draw(lambda: torch.randint(0, n, (cfg.bc_batch_size,)))
        out = self.bc_loss(self.transitions[idx].to(cfg.device))
        opt = self.optimizers["bc"]
        opt.zero_grad(set_to_none=True)
        out["loss_actor"].backward()
        opt.step()
        return {"bc/loss": out["loss_actor"].detach()}

    def _autocast(self) -> torch.autocast:
        """bfloat16 autocast of the transformer updates when ``train_bf16`` (else a no-op)."""
        device_type = torch.device(self.cfg.device).type
        return torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.cfg.train_bf16)

    def make_planner(self, method: str, low: torch.Tensor, high: torch.Tensor) -> Any:
        """The planner of one TAP method, as a policy on raw observations."""
        dtype = torch.bfloat16 if self.cfg.bf16 else None
        return make_tap_planner(
            method, self.vqvae, self.prior, self.stats, self.cfg, low, high, autocast_dtype=dtype
        )

    def evaluate(self) -> list[dict[str, Any]]:
        """Returns of every method (and of the dataset's episodes, for reference)."""
        from torchrl_goalplan.data.reward_tasks import make_reward_env

        cfg = self.cfg
        for m in (self.vqvae, self.prior, self.bc_actor):
            m.eval()
        env0 = make_reward_env(cfg.task)
        low, high = env0.action_spec.space.low, env0.action_spec.space.high
        env0.close()
        rows = [_return_row("dataset (all episodes)", self.dataset_returns.tolist())]
        for method in cfg.methods:
            policy = self.bc_actor if method == "BC" else self.make_planner(method, low, high)
            torch.manual_seed(cfg.eval_seed)
            res = rollout_returns(
                policy, cfg.task, cfg.eval_episodes, cfg.eval_max_steps, cfg.eval_seed
            )
            row = _return_row(method, res["returns"])
            row["mean_length"] = sum(res["lengths"]) / len(res["lengths"])
            row["decisions_per_s"] = res["decisions_per_s"]
            rows.append(row)
        return rows

    def results_table(self, rows: Sequence[dict[str, Any]]) -> str:
        """Rows of :meth:`evaluate` as a markdown table."""
        lines = [
            "| method | episodes | return | std | 95% interval |",
            "|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['episodes']} | {r['mean_return']:.1f} | "
                f"{r['return_std']:.1f} | "
                f"[{r['return_ci95_low']:.1f}, {r['return_ci95_high']:.1f}] |"
            )
        return "\n".join(lines)


def return_score(discount: float, stats: dict[str, torch.Tensor]) -> Any:
    """TAP's plan score: the discounted predicted rewards plus the predicted return-to-go.

    Args:
        discount: the planning discount.
        stats: the standardisation statistics (``rew_*`` and ``rtg_*`` de-standardise).

    Returns:
        A :class:`~torchrl_goalplan.planners.latent_beam.DiscountedReturnScore`.
    """
    from torchrl_goalplan.planners.latent_beam import DiscountedReturnScore

    return DiscountedReturnScore(
        discount,
        reward_loc=float(stats["rew_mean"]),
        reward_scale=float(stats["rew_std"]),
        return_loc=float(stats["rtg_mean"]),
        return_scale=float(stats["rtg_std"]),
    )


def tap_beam_planner(
    method: str, vqvae: Any, prior: Any, cfg: Any, score_fn: Any, **kwargs: Any
) -> Any:
    """The latent beam-search planner of one TAP method (on standardised inputs).

    Args:
        method: ``TAP`` (or any other name: the default planner), ``TAP-prior-shooting``,
            ``TAP-uniform`` (no prior) or ``TAP-no-OOD`` (probability threshold
            ``cfg.no_ood_threshold``).
        vqvae: the trained trajectory VQ-VAE.
        prior: its latent prior.
        cfg: any object with the planner fields of :class:`TAPConfig` (``plan_horizon``,
            ``beam_width``, ``expansion``, ``discount``, ``prob_threshold``, ``prob_weight``
            and, for ``TAP-no-OOD``, ``no_ood_threshold``).
        score_fn: the plan score (:func:`return_score` for reward tasks).
        **kwargs: more :class:`~torchrl_goalplan.planners.latent_beam.LatentBeamPlanner`
            arguments (``goal_key``, ``autocast_dtype``, ...).

    Returns:
        The planner.
    """
    from torchrl_goalplan.planners.latent_beam import LatentBeamPlanner

    kw: dict[str, Any] = dict(
        horizon=cfg.plan_horizon,
        beam_width=cfg.beam_width,
        expansion=cfg.expansion,
        discount=cfg.discount,
        prob_threshold=cfg.prob_threshold,
        prob_weight=cfg.prob_weight,
        score_fn=score_fn,
        **kwargs,
    )
    if method == "TAP-prior-shooting":
        kw["mode"] = "prior_shooting"
    elif method == "TAP-uniform":
        kw["mode"] = "uniform"
    elif method == "TAP-no-OOD":
        kw["prob_threshold"] = cfg.no_ood_threshold
    return LatentBeamPlanner(vqvae, None if method == "TAP-uniform" else prior, **kw)


def make_tap_planner(
    method: str,
    vqvae: Any,
    prior: Any,
    stats: dict[str, torch.Tensor],
    cfg: Any,
    low: torch.Tensor,
    high: torch.Tensor,
    autocast_dtype: torch.dtype | None = None,
) -> NormalizedPlanner:
    """:func:`tap_beam_planner` with :func:`return_score`, as a policy on raw observations.

    Args:
        method: see :func:`tap_beam_planner`.
        vqvae: the trained trajectory VQ-VAE.
        prior: its latent prior.
        stats: the standardisation statistics of the tokens.
        cfg: see :func:`tap_beam_planner`.
        low: lower action bound.
        high: upper action bound.
        autocast_dtype: plan under autocast in this dtype (``None``: off).

    Returns:
        The planner policy.
    """
    score = return_score(cfg.discount, stats)
    planner = tap_beam_planner(method, vqvae, prior, cfg, score, autocast_dtype=autocast_dtype)
    return NormalizedPlanner(planner, stats, low, high)


def rollout_returns(
    policy: Any, task: str, episodes: int, max_steps: int, seed: int
) -> dict[str, Any]:
    """Run ``episodes`` episodes of a reward task as one batch of envs.

    Args:
        policy: a TorchRL policy.
        task: the gymnasium MuJoCo task
            (:func:`~torchrl_goalplan.data.reward_tasks.make_reward_env`).
        episodes: envs, one episode each.
        max_steps: cap on the episode length.
        seed: seed of the envs.

    Returns:
        ``returns`` and ``lengths`` per episode (each counted up to its first ``done``),
        ``decisions_per_s`` (batched env steps per second) and ``wall_s``.
    """
    from torchrl.envs import SerialEnv

    from torchrl_goalplan.data.reward_tasks import make_reward_env

    env = SerialEnv(episodes, lambda: make_reward_env(task))
    env.set_seed(seed)
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            ro = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True)
    finally:
        env.close()
    wall = time.perf_counter() - t0
    done = ro["next", "done"][..., 0]  # (n, T)
    alive = (done.long().cumsum(1) - done.long()) == 0  # every step up to the first done
    return {
        "returns": (ro["next", "reward"][..., 0] * alive).sum(1).tolist(),
        "lengths": alive.sum(1).tolist(),
        "decisions_per_s": int(ro.shape[1]) / wall,
        "wall_s": wall,
    }


def _clipped_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, model: torch.nn.Module):
    """One step with gradient-norm clipping at 1 (the original code), of the ranks' mean."""
    from torchrl_goalplan.distributed import clip_grad_norm_

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()


def _return_row(method: str, returns: list[float]) -> dict[str, Any]:
    from torchrl_goalplan.training import mean_confidence_interval

    mean, lo, hi = mean_confidence_interval(returns)
    n = len(returns)
    std = float(torch.tensor(returns).std()) if n > 1 else 0.0
    return {
        "method": method,
        "episodes": n,
        "mean_return": mean,
        "return_std": std,
        "return_ci95_low": lo,
        "return_ci95_high": hi,
    }
