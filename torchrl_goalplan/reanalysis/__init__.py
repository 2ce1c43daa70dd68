"""GOPlan's intra- and inter-trajectory reanalysis (Wang et al., GOPlan, TMLR 2024).

Everything public is re-exported here, flat (``from torchrl_goalplan.reanalysis import ...``).
"""

from torchrl_goalplan.reanalysis.reanalysis import (
    CASES,
    FAILURE,
    SUCCESS,
    UNCERTAIN,
    GOPlanReanalysis,
    ensemble_disagreement,
    make_reanalysis_buffer,
)

__all__ = [
    "CASES",
    "FAILURE",
    "SUCCESS",
    "UNCERTAIN",
    "GOPlanReanalysis",
    "ensemble_disagreement",
    "make_reanalysis_buffer",
]
