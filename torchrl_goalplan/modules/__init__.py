"""Networks: goal-conditioned critics and actors (state and image inputs).

Everything public is re-exported here, flat (``from torchrl_goalplan.modules import ...``).
"""

from torchrl_goalplan.modules.gc_networks import (
    GCConvEncoder,
    GCImageActor,
    GCImageQValue,
    GCStateActor,
    GCStateQValue,
    make_gc_actor,
    make_gc_qvalue,
)

__all__ = [
    "GCConvEncoder",
    "GCImageActor",
    "GCImageQValue",
    "GCStateActor",
    "GCStateQValue",
    "make_gc_actor",
    "make_gc_qvalue",
]
