"""What every recipe needs around its update: data in, fixed test goals, batched evaluation.

* :func:`load_or_collect`: a LeRobot dataset, collected with the package's collector the first
  time (in a subprocess: training in the process that stepped MuJoCo ran much slower on our
  CPUs, see docs/goplan_example.md), loaded with
  :func:`~torchrl_goalplan.data.load_lerobot_dataset` after that;
* :func:`fixed_test_goals`: the run's held-out goals, generated once and saved in the run folder;
* :func:`evaluate_on_goals`: one episode per test goal in batched envs, with per-goal success,
  final distance and return;
* :func:`success_row`: a result row with its Wilson 95% interval.
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_goalplan.training import mean_confidence_interval, wilson_interval

__all__ = [
    "adam",
    "evaluate_on_goals",
    "fixed_test_goals",
    "load_or_collect",
    "recipe_dataset",
    "success_row",
]


def adam(params: Iterable[torch.Tensor], lr: float, **kwargs: Any) -> torch.optim.Adam:
    """Adam with the fused implementation where torch has one, else the multi-tensor one.

    The fused kernel updates every parameter of the optimiser in one pass; measured on 2 AMD EPYC
    cores with torch 2.15, for the 12 tensors of two 256 x 256 MLPs: 0.46 ms per step fused,
    1.42 ms foreach, 1.83 ms with the default per-tensor loop. The update is the same
    algorithm (``torch.optim.Adam``'s defaults otherwise).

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


def cached_test_goals(
    path: str | Path, task: str, generate: Callable[[], TensorDict]
) -> TensorDict:
    """Test goals kept in one file: loaded from ``path``, generated and saved the first time.

    Every recipe that draws its own kind of goals (env goals, maze goals) keeps them this way,
    so a resumed run, ``torchrl-goalplan eval`` and the cross-breeds see the same goals.

    Args:
        path: the goals file.
        task: task id (checked against the file's).
        generate: draws the goals when the file does not exist yet.

    Returns:
        The goals.
    """
    from torchrl_goalplan.envs import load_test_goals, save_test_goals

    path = Path(path)
    if path.exists():
        return load_test_goals(path, task=task)
    goals = generate()
    save_test_goals(goals, path, task=task)
    return goals


def fixed_test_goals(run_dir: str | Path, task: str, num_goals: int, seed: int) -> TensorDict:
    """The run's test goals: loaded from the run folder, generated and saved the first time.

    Args:
        run_dir: the run folder.
        task: task id.
        num_goals: how many goals.
        seed: seed of :func:`~torchrl_goalplan.envs.generate_test_goals`.

    Returns:
        The goals (batch size ``[num_goals]``).
    """
    from torchrl_goalplan.envs import generate_test_goals

    path = Path(run_dir) / f"test_goals_{task}_n{num_goals}_seed{seed}.pt"
    return cached_test_goals(path, task, lambda: generate_test_goals(task, num_goals, seed=seed))


#: Wrappers applied to every policy :func:`evaluate_on_goals` runs, innermost first; set for a
#: ``with`` block by :func:`torchrl_goalplan.recipes.waypoints.waypoint_evaluation`.
_POLICY_WRAPPERS: list[Callable[[Any], Any]] = []


def evaluate_on_goals(
    task: str,
    goals: TensorDictBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    *,
    num_envs: int,
    steps: int,
    seed: int = 0,
    policy_needs_env: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    parallel: bool = False,
) -> dict[str, torch.Tensor | float]:
    """Run one episode per test goal, ``num_envs`` episodes at a time.

    Env ``i`` of the batch runs goals ``i, i + num_envs, ...`` (the env factory's
    ``test_goal_offset`` / ``test_goal_stride``), so every goal runs exactly once; the goal
    order is checked.

    Args:
        task: task id.
        goals: from :func:`fixed_test_goals`.
        policy: a TensorDict policy (reads the env's keys, writes ``"action"``).
        num_envs: envs stepped together (a divisor of the goal count is used).
        steps: steps per episode.
        seed: seed of the envs.
        policy_needs_env: ``policy`` is a factory ``policy(env) -> policy`` (a planner built
            on the batched env's specs).
        env_kwargs: more keyword arguments of :func:`~torchrl_goalplan.envs.make_env`
            (``from_pixels=True, image_size=64`` for image policies).
        parallel: step the envs in worker processes (:class:`~torchrl.envs.ParallelEnv`)
            instead of in this one (one batched :func:`~torchrl_goalplan.envs.make_env`, a
            vector env with the episodes of a :class:`~torchrl.envs.SerialEnv`); the episodes
            are the same, the policy still runs here, batched over the envs. A policy that keeps its
            state in the TensorDict would lose it between steps there (``ParallelEnv`` returns
            only the env's keys); the package's actors and planners keep theirs in the module.

    Returns:
        ``success`` (bool, per goal, at the last step; for OGBench's tasks, whose test goals
        are its evaluation tasks, OGBench's success: ``reached``, since its evaluation ends an
        episode at the goal), ``reached`` (bool, per goal, at any step),
        ``final_distance`` (per goal), ``return`` (sum of rewards, per goal) and ``seconds``;
        with goals that name their task (OGBench's, ``task_id``), ``task_id`` too.
    """
    from torchrl.envs import ParallelEnv

    from torchrl_goalplan.envs import get_task, make_env

    n = goals.shape[0]
    m = max(d for d in range(1, min(num_envs, n) + 1) if n % d == 0)
    if parallel and m > 1:
        env = ParallelEnv(
            m,
            [  # partials, not lambdas: ParallelEnv pickles them without building an env here
                functools.partial(
                    make_env,
                    task,
                    seed=seed + i,
                    max_episode_steps=steps,
                    test_goals=goals,
                    test_goal_offset=i,
                    test_goal_stride=m,
                    **(env_kwargs or {}),
                )
                for i in range(m)
            ],
        )
    else:  # one vector env: the same episodes as a SerialEnv of those envs (tested), faster
        env = make_env(
            task,
            seed=seed,
            num_envs=m,
            max_episode_steps=steps,
            test_goals=goals,
            **(env_kwargs or {}),
        )
    spec = get_task(task)
    if policy_needs_env:
        policy = policy(env)
    for wrap in _POLICY_WRAPPERS:  # e.g. waypoints (recipes.waypoints.waypoint_evaluation)
        policy = wrap(policy)
    success, reached, distance, returns = [], [], [], []
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            for k in range(n // m):
                td = env.rollout(steps, policy, break_when_any_done=False)
                expected = goals["desired_goal"][k * m : (k + 1) * m]
                if not torch.allclose(td["desired_goal"][:, 0], expected):
                    raise RuntimeError(
                        f"the envs did not run the test goals in order: batch {k} started at "
                        f"{td['desired_goal'][:, 0].tolist()}, expected {expected.tolist()}"
                    )
                final = (td["next", "achieved_goal"][:, -1] - expected).norm(dim=-1)
                distance.append(final)
                success.append(final <= spec.success_threshold)
                reached.append(td["next", "success"].any(1).squeeze(-1))
                returns.append(td["next", "reward"].sum((1, 2)))
    finally:
        env.close()
    reached_any = torch.cat(reached)
    result = {
        # OGBench's evaluation ends an episode at the goal: its success is "reached"
        "success": reached_any if spec.test_goal_method == "tasks" else torch.cat(success),
        "reached": reached_any,
        "final_distance": torch.cat(distance),
        "return": torch.cat(returns),
        "seconds": time.perf_counter() - t0,
    }
    if "task_id" in goals.keys():
        result["task_id"] = goals["task_id"].reshape(n)
    return result


def success_row(method: str, result: Mapping[str, Any], **extra: Any) -> dict[str, Any]:
    """A result row: successes, episodes, rate with its Wilson 95% interval, means.

    Args:
        method: the method's name.
        result: from :func:`evaluate_on_goals`.
        **extra: more columns.

    Returns:
        The row (plain Python values); with ``per_task`` (``{task: [successes, episodes]}``)
        when the result has ``task_id`` (OGBench's 5 evaluation tasks).

    Examples:
        >>> import torch
        >>> result = {"success": torch.tensor([True, False, True, True]),
        ...           "final_distance": torch.zeros(4), "return": torch.ones(4),
        ...           "seconds": 1.0, "task_id": torch.tensor([1, 2, 1, 2])}
        >>> row = success_row("gcbc", result)
        >>> row["successes"], row["per_task"]
        (3, {'1': [2, 2], '2': [1, 2]})
    """
    succ = int(result["success"].sum())
    n = int(result["success"].numel())
    lo, hi = wilson_interval(succ, n)
    reached = result.get("reached")
    returns = result["return"].double()
    ret_mean, ret_lo, ret_hi = mean_confidence_interval(returns.tolist())
    return {
        "method": method,
        "successes": succ,
        "episodes": n,
        "success_rate": succ / max(n, 1),
        "ci95_low": lo,
        "ci95_high": hi,
        "mean_final_distance": float(result["final_distance"].mean()),
        "mean_return": ret_mean,
        "return_std": float(returns.std()) if n > 1 else 0.0,
        "return_ci95_low": ret_lo,
        "return_ci95_high": ret_hi,
        "eval_seconds": float(result["seconds"]),
        **({} if reached is None else {"reached": int(reached.sum())}),
        **_per_task(result),
        **extra,
    }


def _per_task(result: Mapping[str, Any]) -> dict[str, Any]:
    """``{"per_task": {task: [successes, episodes]}}`` when the goals name their task."""
    task_id = result.get("task_id")
    if task_id is None:
        return {}
    success = result["success"].reshape(-1)
    tasks = torch.unique(task_id).tolist()
    return {
        "per_task": {
            str(t): [int(success[task_id == t].sum()), int((task_id == t).sum())] for t in tasks
        }
    }


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Rows of :func:`success_row` as a markdown table (rates in %).

    Rows with ``per_task`` successes (OGBench's tasks) get a last column ``per task``:
    successes per task, in task order.
    """
    per_task = any("per_task" in r for r in rows)
    extra = (" per task |", "---|") if per_task else ("", "")
    lines = [
        "| method | success | 95% interval | mean final distance | return (std) "
        "| return 95% interval |" + extra[0],
        "|---|---|---|---|---|---|" + extra[1],
    ]
    for r in rows:
        tasks = r.get("per_task", {})
        cell = f" {', '.join(f'{s}/{n}' for s, n in tasks.values()) or '-'} |" if per_task else ""
        lines.append(
            f"| {r['method']} | {100 * r['success_rate']:.1f}% ({r['successes']}/{r['episodes']})"
            f" | [{100 * r['ci95_low']:.1f}, {100 * r['ci95_high']:.1f}] | "
            f"{r['mean_final_distance']:.4f} | {r['mean_return']:.2f} ({r['return_std']:.2f}) | "
            f"[{r['return_ci95_low']:.2f}, {r['return_ci95_high']:.2f}] |" + cell
        )
    return "\n".join(lines)
