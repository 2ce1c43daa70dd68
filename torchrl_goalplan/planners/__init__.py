"""Planners: goal-conditioned CEM (MBOLD), ensemble rollouts (GOPlan), latent beam search (TAP).

Everything public is re-exported here, flat (``from torchrl_goalplan.planners import ...``).
"""

from torchrl_goalplan.planners.cem import MBOLD_INIT_STD, CEMResult, GoalConditionedCEMPlanner
from torchrl_goalplan.planners.common import (
    CallableCost,
    CorrelatedNoiseSampler,
    LastStateMSECost,
    PlanningCost,
    PredictiveModel,
    QValueCost,
    TensorDictCallable,
    as_tensor_callable,
    correlated_noise_filter_matrix,
)
from torchrl_goalplan.planners.compose import (
    GoalModelEnv,
    GoalValueCost,
    LearnedDistanceCost,
    RewardSumCost,
    RolloutModel,
    SimulatorModel,
    StepModel,
    StepOfRolloutModel,
    TrajectoryCostScore,
    as_rollout_model,
    as_step_model,
)
from torchrl_goalplan.planners.goplan import (
    AchievedGoalThresholdReward,
    EnsembleDynamics,
    FunctionEnsemble,
    GoalReward,
    GOPlanPlanner,
    ProposalPolicy,
    as_policy_fn,
)
from torchrl_goalplan.planners.latent_beam import DiscountedReturnScore, LatentBeamPlanner

__all__ = [
    "GoalModelEnv",
    "GoalValueCost",
    "LearnedDistanceCost",
    "RewardSumCost",
    "RolloutModel",
    "SimulatorModel",
    "StepModel",
    "StepOfRolloutModel",
    "TrajectoryCostScore",
    "as_rollout_model",
    "as_step_model",
    "AchievedGoalThresholdReward",
    "DiscountedReturnScore",
    "EnsembleDynamics",
    "FunctionEnsemble",
    "GOPlanPlanner",
    "GoalReward",
    "LatentBeamPlanner",
    "ProposalPolicy",
    "as_policy_fn",
    "MBOLD_INIT_STD",
    "CEMResult",
    "GoalConditionedCEMPlanner",
    "CallableCost",
    "CorrelatedNoiseSampler",
    "LastStateMSECost",
    "PlanningCost",
    "PredictiveModel",
    "QValueCost",
    "TensorDictCallable",
    "as_tensor_callable",
    "correlated_noise_filter_matrix",
]
