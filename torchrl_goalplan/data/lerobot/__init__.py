"""LeRobot dataset I/O: one import point for the writer, the loader and the schema.

* :mod:`torchrl_goalplan.data.lerobot_schema`: :data:`DEFAULT_KEY_MAP` (LeRobot feature name ->
  TensorDict key) and :class:`LeRobotDatasetError`.
* :mod:`torchrl_goalplan.data.lerobot_writer`: :class:`LeRobotWriter`, episode TensorDicts ->
  a LeRobot v3.0 dataset.
* :mod:`torchrl_goalplan.data.lerobot_reader`: :func:`load_lerobot_dataset` (a LeRobot v3.0
  dataset -> one flat TensorDict of transitions) and :func:`make_replay_buffer`.
"""

from torchrl_goalplan.data.lerobot_reader import (
    load_lerobot_dataset,
    make_replay_buffer,
    read_sidecar,
)
from torchrl_goalplan.data.lerobot_schema import (
    DEFAULT_KEY_MAP,
    SIDECAR_PATH,
    LeRobotDatasetError,
    normalize_key_map,
)
from torchrl_goalplan.data.lerobot_writer import LeRobotWriter, features_from_tensordict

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
