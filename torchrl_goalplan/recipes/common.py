"""What every recipe needs around its update: data in, fixed test goals, batched evaluation.

* :func:`load_or_collect`: a LeRobot dataset, collected with the package's collector the first
  time (in a subprocess: training in the process that stepped MuJoCo ran much slower on our
  CPUs, see docs/goplan_example.md), loaded with
  :func:`~torchrl_goalplan.data.load_lerobot_dataset` after that;
* the evaluation contract (:func:`evaluate_on_goals`, :func:`success_row`,
  :func:`markdown_table`, the run's test goals) lives in
  :mod:`torchrl_goalplan.recipes.evaluation` and is re-exported here.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from torchrl_goalplan._deprecation import renamed
from torchrl_goalplan.recipes.evaluation import (  # noqa: F401 (former home: still importable)
    evaluate_on_goals,
    markdown_table,
    run_test_goals,
    success_row,
)

__all__ = ["adam", "load_or_collect", "recipe_dataset"]


def adam(params: Iterable[torch.Tensor], lr: float, **kwargs: Any) -> torch.optim.Adam:
    """Adam with the fused implementation where torch has one, else the multi-tensor one.

    The fused kernel updates every parameter of the optimiser in one pass (several times faster
    than the per-tensor loop for the recipes' small MLPs; ``docs/recipes.md``). The update is
    the same algorithm (``torch.optim.Adam``'s defaults otherwise).

    Args:
        params: the parameters (all on one device).
        lr: learning rate.
        **kwargs: other ``torch.optim.Adam`` arguments.

    Returns:
        The optimiser.

    Examples:
        >>> opt = adam(torch.nn.Linear(3, 2).parameters(), lr=1e-3)
        >>> opt.defaults["fused"] or opt.defaults["foreach"]
        True
    """
    params = list(params)
    fusable = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    if fusable:
        return torch.optim.Adam(params, lr=lr, fused=True, **kwargs)
    return torch.optim.Adam(params, lr=lr, foreach=True, **kwargs)


def load_or_collect(
    root: str | Path,
    *,
    task: str,
    policy: str,
    num_episodes: int,
    episode_steps: int,
    seed: int,
    num_envs: int = 1,
    parallel: bool = False,
    policy_kwargs: Mapping[str, Any] | None = None,
    from_pixels: bool = False,
    image_size: int = 64,
    env_kwargs: Mapping[str, Any] | None = None,
) -> TensorDict:
    """Load the LeRobot dataset at ``root``, collecting it first if the folder does not exist.

    A ``root`` ending in ``.npz`` is an OGBench dataset file (Park et al. 2024), read with
    :func:`~torchrl_goalplan.data.load_ogbench_dataset` for ``task`` (which checks that the
    file fits the task's env); it is never collected.

    Args:
        root: the dataset folder, or an OGBench ``.npz`` file.
        task: task id of :func:`~torchrl_goalplan.envs.make_env`.
        policy: behaviour policy name of :func:`~torchrl_goalplan.data.make_policy`.
        num_episodes: episodes to collect.
        episode_steps: steps per episode.
        seed: collection seed.
        num_envs: envs stepped together while collecting.
        parallel: step them in worker processes (the collector's ``--parallel``).
        policy_kwargs: passed to the behaviour policy (``--policy-kwarg k=v``).
        from_pixels: also record ``image_size`` x ``image_size`` renders (``"pixels"``) and
            goal renders (``"goal_pixels"``) (the collector's ``--pixels``); ``("next",
            "pixels")`` is then built on loading by shifting, dropping each episode's last frame.
        image_size: side of the renders.
        env_kwargs: more :func:`~torchrl_goalplan.envs.make_env` arguments of the collection
            envs (the collector's ``--env-kwarg``), e.g. Meta-World reset ranges.

    Returns:
        The dataset, one flat TensorDict of transitions.

    Raises:
        RuntimeError: if ``root`` holds an interrupted collection (its sidecar says so) or the
            collector failed.
        FileNotFoundError: if ``root`` is an ``.npz`` path that does not exist.
        OGBenchDatasetError: if the ``.npz`` file is not a dataset of ``task``.
    """
    from torchrl_goalplan.data import load_lerobot_dataset, load_ogbench_dataset, read_sidecar

    root = Path(root)
    if root.suffix == ".npz":
        if not root.exists():
            raise FileNotFoundError(
                f"dataset_root {root} does not exist (an .npz dataset is read, never collected)"
            )
        return load_ogbench_dataset(root, task=task)
    if not root.exists():
        cmd = [
            sys.executable, "-m", "torchrl_goalplan.cli", "collect", "--env", task,
            "--episodes", str(num_episodes), "--episode-steps", str(episode_steps),
            "--policy", policy, "--num-envs", str(num_envs), "--root", str(root),
            "--seed", str(seed),
        ]  # fmt: skip
        if parallel:
            cmd.append("--parallel")
        if from_pixels:
            cmd += ["--pixels", "--image-size", str(image_size)]
        for key, value in (policy_kwargs or {}).items():
            cmd += ["--policy-kwarg", f"{key}={json.dumps(value)}"]
        for key, value in (env_kwargs or {}).items():
            cmd += ["--env-kwarg", f"{key}={json.dumps(value)}"]
        # the collector's progress bar (stderr) is passed through; its tail names a failure
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        tail = ""
        for chunk in iter(lambda: proc.stderr.read(512), ""):
            sys.stderr.write(chunk)
            tail = (tail + chunk)[-2000:]
        if proc.wait():
            raise RuntimeError(f"collection failed ({' '.join(cmd)}):\n{tail}")
    sidecar = read_sidecar(root) or {}
    if sidecar.get("complete") is False:
        raise RuntimeError(f"{root} is an interrupted collection; remove it or pick another root")
    return load_lerobot_dataset(root)


def recipe_dataset(
    recipe: Any,
    *,
    policy: str,
    policy_kwargs: Mapping[str, Any] | None = None,
    from_pixels: bool = False,
    image_size: int = 64,
    env_kwargs: Mapping[str, Any] | None = None,
) -> TensorDict:
    """:func:`load_or_collect` with a recipe config's data fields.

    Reads ``dataset_root`` (``''``: ``<run_dir>/dataset``; a path ending in ``.npz``: an OGBench
    dataset file), ``task``, ``num_episodes``,
    ``episode_steps``, ``collect_envs`` and ``seed`` from ``recipe.cfg``.

    Args:
        recipe: the recipe.
        policy: behaviour policy name of :func:`~torchrl_goalplan.data.make_policy`.
        policy_kwargs: its keyword arguments.
        from_pixels: also record renders and goal renders (see :func:`load_or_collect`).
        image_size: side of the renders.
        env_kwargs: more :func:`~torchrl_goalplan.envs.make_env` arguments of the collection.

    Returns:
        The dataset, one flat TensorDict of transitions.
    """
    cfg = recipe.cfg
    root = Path(cfg.dataset_root) if cfg.dataset_root else recipe.run_dir / "dataset"
    return load_or_collect(
        root,
        task=cfg.task,
        policy=policy,
        num_episodes=cfg.num_episodes,
        episode_steps=cfg.episode_steps,
        seed=cfg.seed,
        num_envs=cfg.collect_envs,
        parallel=getattr(cfg, "env_workers", False),
        policy_kwargs=policy_kwargs,
        from_pixels=from_pixels,
        image_size=image_size,
        env_kwargs=env_kwargs,
    )


#: Former names, kept for one release (see :mod:`torchrl_goalplan.recipes.evaluation`).
fixed_test_goals = renamed("torchrl_goalplan.recipes.common.fixed_test_goals", run_test_goals)
