"""Online RL agents that make behaviour data: a short SAC run whose replay becomes a dataset.

They sit below :mod:`torchrl_goalplan.data` (which writes their episodes as datasets) and import
nothing of this package but :mod:`torchrl_goalplan.training`.

Example:
    >>> from torchrl_goalplan.agents import SACConfig
    >>> SACConfig(total_steps=100, init_random_steps=10).batch_size
    256
"""

from torchrl_goalplan.agents.sac import EPISODE_KEYS, SACConfig, make_sac_actor, train_sac

__all__ = ["EPISODE_KEYS", "SACConfig", "make_sac_actor", "train_sac"]
