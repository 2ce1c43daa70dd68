"""LeRobot v3.0 datasets: the schema, the writer, the reader and the replay buffer over them.

* :mod:`~torchrl_goalplan.data.lerobot.schema`: :data:`DEFAULT_KEY_MAP` (LeRobot feature name
  -> TensorDict key) and :class:`LeRobotDatasetError`.
* :mod:`~torchrl_goalplan.data.lerobot.writer`: :class:`LeRobotWriter`, episode TensorDicts ->
  a LeRobot v3.0 dataset.
* :mod:`~torchrl_goalplan.data.lerobot.reader`: :func:`load_lerobot_dataset` (a LeRobot v3.0
  dataset -> one flat TensorDict of transitions), on top of
  :mod:`~torchrl_goalplan.data.lerobot.metadata` (``info.json``, the sidecar, ``meta/episodes``
  and the row checks) and :mod:`~torchrl_goalplan.data.lerobot.columns` (feature decoding).
* :mod:`~torchrl_goalplan.data.lerobot.replay`: :func:`make_replay_buffer`.

Imports nothing of :mod:`torchrl_goalplan` but :mod:`torchrl_goalplan.compat`: the other
subpackages of :mod:`torchrl_goalplan.data` build on this one.

Example:
    >>> from torchrl_goalplan.data.lerobot import DEFAULT_KEY_MAP
    >>> DEFAULT_KEY_MAP["observation.state"]
    'observation'
"""

from torchrl_goalplan.data.lerobot.metadata import read_sidecar
from torchrl_goalplan.data.lerobot.reader import load_lerobot_dataset
from torchrl_goalplan.data.lerobot.replay import make_replay_buffer
from torchrl_goalplan.data.lerobot.schema import (
    DEFAULT_KEY_MAP,
    SIDECAR_PATH,
    LeRobotDatasetError,
    normalize_key_map,
)
from torchrl_goalplan.data.lerobot.writer import LeRobotWriter, features_from_tensordict

__all__ = [
    "DEFAULT_KEY_MAP",
    "SIDECAR_PATH",
    "LeRobotDatasetError",
    "LeRobotWriter",
    "features_from_tensordict",
    "load_lerobot_dataset",
    "make_replay_buffer",
    "normalize_key_map",
    "read_sidecar",
]
