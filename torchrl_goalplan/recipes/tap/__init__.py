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
(:mod:`torchrl_goalplan.data.collection.reward_tasks`, made in a subprocess when missing);
returns-to-go use the termination penalty -100 of the original locomotion configs, and chunks may
run past a terminal step into an absorbing padding (:class:`ChunkSampler`).

Evaluation (``methods``): ``TAP`` (latent beam search, beam 64 x expansion 4, horizon 15,
probability threshold 0.05 with weight 500), the ablations ``TAP-prior-shooting``,
``TAP-uniform`` and ``TAP-no-OOD``, and ``BC``; each for ``eval_episodes`` episodes run as one
batch of envs; the return's mean, std and 95% interval.

Examples:
    >>> cfg = TAPConfig.from_sources(preset="quick")
    >>> cfg.steps == cfg.vqvae_steps + cfg.prior_steps + cfg.bc_steps
    True
"""

from torchrl_goalplan.recipes.tap.config import METHODS, TAPConfig, TAPModelConfig
from torchrl_goalplan.recipes.tap.data import ChunkSampler, add_return_tokens
from torchrl_goalplan.recipes.tap.evaluation import rollout_returns
from torchrl_goalplan.recipes.tap.models import _clipped_step as _clipped_step  # tap_goal's
from torchrl_goalplan.recipes.tap.models import build_tap_models, transformer_adamw
from torchrl_goalplan.recipes.tap.planning import (
    NormalizedPlanner,
    make_tap_planner,
    return_score,
    tap_beam_planner,
)
from torchrl_goalplan.recipes.tap.recipe import TAPRecipe

__all__ = [
    "METHODS",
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
