"""Networks of MBOLD, TAP and GOPlan.

Goal-conditioned critics and actors (MBOLD), trajectory VQ-VAE and latent prior (TAP),
conditional GAN, goal value and dynamics ensemble (GOPlan).

Everything public is re-exported here, flat (``from torchrl_goalplan.modules import ...``).
"""

from torchrl_goalplan.modules.cgan import (
    CGANDiscriminator,
    CGANDiscriminatorNet,
    CGANGenerator,
    CGANGeneratorNet,
)
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble, EnsembleLinear, EnsembleMLP
from torchrl_goalplan.modules.gc_actor import GCActor, GCActorNet, GCCVAEActor, GCGaussianActor
from torchrl_goalplan.modules.gc_networks import (
    GCConvEncoder,
    GCImageActor,
    GCImageQValue,
    GCStateActor,
    GCStateQValue,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.modules.goal_value import GoalValue, GoalValueNet
from torchrl_goalplan.modules.image_predictor import (
    ConvActionConditionedPredictor,
    ConvLatentActionPredictor,
)
from torchrl_goalplan.modules.input_norm import Standardize, StandardizedInputs
from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.pair_mlp import PairMLP
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.modules.trajectory_vqvae import (
    CausalSelfAttention,
    GPTBlock,
    TrajectoryVQVAE,
    VectorQuantizerEMA,
    init_gpt_weights,
)
from torchrl_goalplan.modules.vae import ConvVAE, StateVAE, VAELatentDistance

__all__ = [
    "CGANDiscriminator",
    "CGANDiscriminatorNet",
    "CGANGenerator",
    "CGANGeneratorNet",
    "CausalSelfAttention",
    "ConvActionConditionedPredictor",
    "ConvLatentActionPredictor",
    "ConvVAE",
    "DynamicsEnsemble",
    "EnsembleLinear",
    "EnsembleMLP",
    "GCActor",
    "GCActorNet",
    "GCConvEncoder",
    "GCCVAEActor",
    "GCGaussianActor",
    "GCImageActor",
    "GCImageQValue",
    "GCStateActor",
    "GCStateQValue",
    "GPTBlock",
    "GoalValue",
    "GoalValueNet",
    "LatentPrior",
    "PairMLP",
    "ResidualStatePredictor",
    "Standardize",
    "StandardizedInputs",
    "StateVAE",
    "TrajectoryVQVAE",
    "VAELatentDistance",
    "VectorQuantizerEMA",
    "init_gpt_weights",
    "make_gc_actor",
    "make_gc_qvalue",
]
