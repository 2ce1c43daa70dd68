"""Losses, one per file; everything public is re-exported here, flat.

``from torchrl_goalplan.objectives import GCDistanceLoss``.
"""

from torchrl_goalplan.objectives.awcgan import (
    AdvantageWeightedCGANLoss,
    exponential_advantage_weight,
)
from torchrl_goalplan.objectives.dynamics import DynamicsEnsembleLoss
from torchrl_goalplan.objectives.gc_distance import GCDistanceLoss, qvalue_to_distance
from torchrl_goalplan.objectives.gcsl import GCSLLoss, WGCSLLoss
from torchrl_goalplan.objectives.goal_value import GoalValueLoss, one_step_goal_advantage
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.objectives.temporal_distance import TemporalDistanceLoss
from torchrl_goalplan.objectives.vae import VAELoss
from torchrl_goalplan.objectives.vqvae import (
    TrajectoryVQVAELoss,
    codebook_statistics,
    compute_returns_to_go,
)

__all__ = [
    "AdvantageWeightedCGANLoss",
    "DynamicsEnsembleLoss",
    "GCDistanceLoss",
    "GCSLLoss",
    "WGCSLLoss",
    "GoalValueLoss",
    "LatentPriorLoss",
    "MultiStepPredictionLoss",
    "TemporalDistanceLoss",
    "TrajectoryVQVAELoss",
    "VAELoss",
    "codebook_statistics",
    "compute_returns_to_go",
    "exponential_advantage_weight",
    "one_step_goal_advantage",
    "qvalue_to_distance",
]
