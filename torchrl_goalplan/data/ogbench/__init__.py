"""OGBench's dataset files (``.npz``) in and out of the package's TorchRL layout.

OGBench (Park et al. 2024, "OGBench: Benchmarking Offline Goal-Conditioned RL",
arXiv:2410.20092) ships its datasets as NumPy ``.npz`` files (``~/.ogbench/data/*.npz``, read by
``ogbench.utils.load_dataset``). A file holds one row per visited state, trajectories stored
one after the other:

=================  =========================  ============================================
key                dtype, shape               meaning
=================  =========================  ============================================
``observations``   float32 ``(M, obs_dim)``,  the state at each row (``visual-*`` files:
                   or uint8 ``(M, H, W, 3)``  64x64 RGB frames)
``actions``        float32 ``(M, act_dim)``   the action taken at that row
``terminals``      float32 ``(M,)``           1 on each trajectory's last row, else 0
``qpos``,          float ``(M, ...)``         MuJoCo's positions / velocities (and the
``qvel``,                                     buttons of ``scene`` / ``puzzle``) of the
``button_states``                             state, OGBench's "info" keys
=================  =========================  ============================================

The last row of a trajectory is its final state: its action starts no transition. ``ogbench.
utils.load_dataset`` turns a file into a *regular* dict (``next_observations``, the last rows
dropped, ``terminals`` moved to each trajectory's last transition) or a *compact* one
(``valids`` = 0 on the last rows). :func:`load_ogbench_dataset` reads all three: OGBench's files,
and either dict saved with ``np.savez``.

In memory the data become one flat TensorDict of transitions ``[N]`` (docs/conventions.md):
``observation`` (uint8 ``pixels`` for the visual datasets), ``achieved_goal``, ``proprio``
(where the task has one), ``action``, the same keys under ``"next"``, ``episode``, ``step``, and
``("next", "done" / "terminated" / "truncated")``. OGBench's trajectories end by a time limit,
so ``truncated`` (and ``done``) is set on each trajectory's last transition and ``terminated``
is never set. The achieved goal follows OGBench's goal representation
(``ogbench.relabel_utils.add_oracle_reps``), which is also what ``make_env``'s OGBench adapters
use: see :func:`ogbench_achieved_goal`.

* :mod:`~torchrl_goalplan.data.ogbench.conventions`: each task's achieved goal and proprio
  in OGBench's arrays, :func:`ogbench_achieved_goal`, :class:`OGBenchDatasetError`.
* :mod:`~torchrl_goalplan.data.ogbench.reader`: :func:`load_ogbench_dataset`.
* :mod:`~torchrl_goalplan.data.ogbench.writer`: :func:`export_ogbench_dataset`.
* :mod:`~torchrl_goalplan.data.ogbench.convert`: :func:`convert_dataset` (``.npz`` <->
  LeRobot) and :func:`ogbench_experience_replay`, TorchRL's dataset registry entry.

May import :mod:`torchrl_goalplan.data.lerobot` (conversion to and from LeRobot) and
:mod:`torchrl_goalplan.envs` (the task table); never the other subpackages of
:mod:`torchrl_goalplan.data`.

Example:
    >>> from torchrl_goalplan.data.ogbench import OGBENCH_INFO_KEYS
    >>> OGBENCH_INFO_KEYS
    ('qpos', 'qvel', 'button_states')
"""

from torchrl_goalplan.data.ogbench.conventions import (
    DEFAULT_DATASET_DIR,
    OGBENCH_INFO_KEYS,
    OGBENCH_KEY_MAP,
    OGBenchDatasetError,
    ogbench_achieved_goal,
)
from torchrl_goalplan.data.ogbench.convert import convert_dataset, ogbench_experience_replay
from torchrl_goalplan.data.ogbench.reader import load_ogbench_dataset
from torchrl_goalplan.data.ogbench.writer import export_ogbench_dataset

__all__ = [
    "DEFAULT_DATASET_DIR",
    "OGBENCH_INFO_KEYS",
    "OGBENCH_KEY_MAP",
    "OGBenchDatasetError",
    "convert_dataset",
    "export_ogbench_dataset",
    "load_ogbench_dataset",
    "ogbench_achieved_goal",
    "ogbench_experience_replay",
]
