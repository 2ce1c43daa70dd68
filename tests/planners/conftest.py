import pytest
from torchrl.data import Bounded

from torchrl_goalplan.planners import GoalConditionedCEMPlanner, LastStateMSECost


@pytest.fixture
def tiny_cem():
    """A small CEM planner on a 2-d point mass (``s' = s + a``), built with any overrides."""

    def make(**kw):
        return GoalConditionedCEMPlanner(
            lambda obs, actions: obs.unsqueeze(1) + actions.cumsum(1),
            LastStateMSECost(),
            Bounded(-1.0, 1.0, shape=(2,)),
            **{
                "num_candidates": 16,
                "num_elites": 4,
                "horizon": 3,
                "replan_every": 1,
                "init_std": 0.5,
                **kw,
            },
        )

    return make
