"""The LeRobot <-> TensorDict feature schema shared by the writer and the loader.

:data:`DEFAULT_KEY_MAP` is the schema of docs/conventions.md.
"""

from __future__ import annotations

from collections.abc import Mapping

from tensordict.utils import NestedKey

__all__ = [
    "DEFAULT_KEY_MAP",
    "SIDECAR_PATH",
    "LeRobotDatasetError",
    "normalize_key_map",
    "LEROBOT_DEFAULT_COLUMNS",
    "DONE_KEYS",
]

#: Our metadata file, written next to LeRobot's ``meta/info.json``.
SIDECAR_PATH = "meta/torchrl_goalplan.json"

#: LeRobot feature name -> TensorDict key, the schema our collector writes
#: (docs/conventions.md). Features absent from a dataset are skipped when this default is used.
DEFAULT_KEY_MAP: dict[str, NestedKey] = {
    "observation.state": "observation",
    "observation.achieved_goal": "achieved_goal",
    "observation.desired_goal": "desired_goal",
    "observation.proprio": "proprio",
    "observation.image": "pixels",
    "observation.goal_image": "goal_pixels",
    "action": "action",
    "next.reward": ("next", "reward"),
    "next.done": ("next", "done"),
    "next.terminated": ("next", "terminated"),
    "next.truncated": ("next", "truncated"),
    "next.success": ("next", "success"),
    "next.observation.state": ("next", "observation"),
    "next.observation.achieved_goal": ("next", "achieved_goal"),
    "next.observation.desired_goal": ("next", "desired_goal"),
    "next.observation.proprio": ("next", "proprio"),
    "next.observation.image": ("next", "pixels"),
}

#: LeRobot's own bookkeeping columns; never part of a key map.
LEROBOT_DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

#: TensorDict keys with TorchRL's done semantics, always bool ``(1,)``.
DONE_KEYS: tuple[tuple[str, str], ...] = (
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


class LeRobotDatasetError(ValueError):
    """A path is not a readable LeRobot v3.0 dataset, or its content is inconsistent."""


def _as_key(key: NestedKey) -> NestedKey:
    if isinstance(key, str):
        return key
    key = tuple(key)
    return key[0] if len(key) == 1 else key


def normalize_key_map(key_map: Mapping[str, NestedKey]) -> dict[str, NestedKey]:
    """Check a key map and turn list keys into tuples.

    Args:
        key_map: LeRobot feature name -> TensorDict key (a string or a tuple such as
            ``("next", "reward")``).

    Returns:
        A new dict with canonical keys.

    Raises:
        ValueError: if two features map to the same TensorDict key, or a key is not a string or
            tuple of strings.

    Examples:
        >>> normalize_key_map({"next.reward": ["next", "reward"], "action": "action"})
        {'next.reward': ('next', 'reward'), 'action': 'action'}
    """
    out: dict[str, NestedKey] = {}
    seen: dict[NestedKey, str] = {}
    for feature, key in key_map.items():
        if not isinstance(key, str) and not (
            isinstance(key, (tuple, list)) and key and all(isinstance(k, str) for k in key)
        ):
            raise ValueError(f"Key map entry {feature!r}: {key!r} is not a str or tuple of str.")
        key = _as_key(key)
        if key in seen:
            raise ValueError(
                f"Features {seen[key]!r} and {feature!r} both map to the TensorDict key {key!r}."
            )
        seen[key] = feature
        out[feature] = key
    return out
