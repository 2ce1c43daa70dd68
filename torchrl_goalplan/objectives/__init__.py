"""Losses, one per file; everything public is re-exported here, flat.

``from torchrl_goalplan.objectives import GCDistanceLoss``.
"""

from torchrl_goalplan.objectives.gc_distance import GCDistanceLoss, qvalue_to_distance

__all__ = ["GCDistanceLoss", "qvalue_to_distance"]
