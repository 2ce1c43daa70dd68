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

from torchrl_goalplan.modules import PairMLP, StandardizedInputs
from torchrl_goalplan.planners import QShootingPolicy, actor_policy, random_policy
from torchrl_goalplan.recipes.mbold.config import (
    FAMILIES,
    METHODS,
    CEMConfig,
    MBOLDBaseConfig,
    MBOLDConfig,
)
from torchrl_goalplan.recipes.mbold.goals import (
    achieved_slice,
    goal_strategies,
    make_test_goals,
    mbold_goal_kind,
)
from torchrl_goalplan.recipes.mbold.plots import save_heatmaps
from torchrl_goalplan.recipes.mbold.policies import make_cem_planner
from torchrl_goalplan.recipes.mbold.recipe import MBOLDRecipe
from torchrl_goalplan.recipes.mbold.updates import distance_update, prediction_update

__all__ = [
    "CEMConfig",
    "MBOLDBaseConfig",
    "FAMILIES",
    "METHODS",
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
    "mbold_goal_kind",
    "random_policy",
    "save_heatmaps",
]
