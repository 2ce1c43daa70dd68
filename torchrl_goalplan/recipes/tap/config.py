"""The configs of TAP: the model section (shared with ``tap-goal``) and the ``tap`` config."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_goalplan.recipes.config import ConfigError
from torchrl_goalplan.recipes.engine import TrainConfig

__all__ = ["METHODS", "TAPConfig", "TAPModelConfig"]


METHODS = ("TAP", "TAP-prior-shooting", "TAP-uniform", "TAP-no-OOD", "BC")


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
    "Gymnasium MuJoCo reward task (torchrl_goalplan.data.collection.reward_tasks)."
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
