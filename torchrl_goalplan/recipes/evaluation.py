"""The engine's evaluation contract: one runner for every method of every recipe.

A recipe that evaluates declares its ``methods``, its test goals
(:meth:`~torchrl_goalplan.recipes.engine.Recipe.test_goals`), how its episodes run
(:class:`EvalSettings`) and one ``make_policy(method, env) -> TensorDict policy``;
:func:`evaluate_recipe` runs every method through :func:`evaluate_on_goals` and makes one
:func:`success_row` per method. Methods taken from several runs (the cross-breeds) are a mapping
``name -> make_policy(env)`` handed to :func:`evaluate_methods`, the same runner.

Every episode of every method goes through one step loop, :func:`run_episodes`: a batch of envs,
the policy batched over them, per-env success at any step and at the end, the first step of
success, the return up to the first ``done``, the final distance to the goal, and the policy's
decisions per second. Reward tasks without goals (TAP on Hopper) use the same loop through
:func:`~torchrl_goalplan.recipes.tap.rollout_returns`.

Examples:
    >>> from torchrl_goalplan.envs import generate_test_goals
    >>> goals = generate_test_goals("PointMaze_UMaze-v3", 2, seed=0)
    >>> def still(env):  # a policy factory: zero actions in the batched env
    ...     def policy(td):
    ...         td["action"] = env.action_spec.zero()
    ...         return td
    ...     return policy
    >>> result = evaluate_methods({"still": still}, "PointMaze_UMaze-v3", goals,
    ...                           EvalSettings(steps=5, num_envs=2))
    >>> result[0]["method"], result[0]["episodes"]
    ('still', 2)
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, ParallelEnv

from torchrl_goalplan.data.collection.maze_expert import MazeGeometry
from torchrl_goalplan.envs import (
    generate_test_goals,
    get_task,
    load_test_goals,
    make_env,
    save_test_goals,
)
from torchrl_goalplan.envs.adapters import make_goal_env
from torchrl_goalplan.training import mean_confidence_interval, wilson_interval

__all__ = [
    "EvalSettings",
    "eval_mode",
    "evaluate_methods",
    "evaluate_on_goals",
    "evaluate_recipe",
    "markdown_table",
    "maze_goals",
    "run_episodes",
    "run_test_goals",
    "success_row",
]

Policy = Callable[[TensorDictBase], TensorDictBase]
PolicyFactory = Callable[[EnvBase], Policy]

#: Wrappers applied to every policy :func:`evaluate_methods` runs, innermost first; set for a
#: ``with`` block by :func:`torchrl_goalplan.recipes.waypoints.waypoint_evaluation`.
_POLICY_WRAPPERS: list[Callable[[Any], Any]] = []


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """How a recipe's test episodes run (the part of the evaluation contract besides methods).

    Args:
        steps: steps per episode.
        num_envs: envs stepped together (a divisor of the goal count is used); ``None``: every
            goal in one batch.
        seed: seed of the envs, and of torch before each method's episodes.
        success: what ``success`` means: ``"final"`` (within the threshold at the last step),
            ``"any"`` (reached at any step) or ``"auto"`` (``"any"`` on OGBench's tasks, whose
            evaluation ends an episode at the goal; ``"final"`` otherwise).
        stop_at_success: envs that reached their goal stop asking the policy (zero actions
            until the batch ends) and the batch ends when all succeeded (the ``tap-goal``
            recipe's protocol; ``success`` should then be ``"any"``).
        env_kwargs: more keyword arguments of :func:`~torchrl_goalplan.envs.make_env`
            (``from_pixels=True, image_size=64`` for image policies).
        parallel: step the envs in worker processes (:class:`~torchrl.envs.ParallelEnv`)
            instead of one batched :func:`~torchrl_goalplan.envs.make_env`; same episodes.
        device: where the policy runs (the envs' tensors go there and the actions come back);
            ``None``: where the envs are.

    Examples:
        >>> EvalSettings(steps=50, num_envs=10).success
        'auto'
    """

    steps: int
    num_envs: int | None = None
    seed: int = 0
    success: Literal["auto", "final", "any"] = "auto"
    stop_at_success: bool = False
    env_kwargs: Mapping[str, Any] | None = None
    parallel: bool = False
    device: str | torch.device | None = None

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"EvalSettings.steps must be >= 1, got {self.steps}")
        if self.num_envs is not None and self.num_envs < 1:
            raise ValueError(f"EvalSettings.num_envs must be >= 1 or None, got {self.num_envs}")
        if self.success not in ("auto", "final", "any"):
            raise ValueError(
                f"EvalSettings.success must be 'auto', 'final' or 'any', got {self.success!r}"
            )


# ----------------------------------------------------------------------------------- test goals
GoalKind = Literal["auto", "rollout", "active", "maze"]


def run_test_goals(
    run_dir: str | Path,
    task: str,
    num_goals: int,
    seed: int,
    *,
    kind: GoalKind = "auto",
    cells: tuple[int, int] = (2, 4),
    horizon: int | None = None,
    noise_std: tuple[float, ...] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    check: EvalSettings | None = None,
) -> TensorDict:
    """A run's fixed test goals: loaded from the run folder, made and saved the first time.

    Every recipe, ``torchrl-goalplan eval`` and the cross-breeds take their goals here, so a
    resumed run and a later evaluation see the same goals. The kinds:

    * ``"auto"``: the task's own protocol (:func:`~torchrl_goalplan.envs.generate_test_goals`:
      MBOLD's held-out random rollouts on Meta-World, OGBench's 5 evaluation tasks, the env's
      seeded goals otherwise), in ``test_goals_{task}_n{num_goals}_seed{seed}.pt``;
    * ``"rollout"``: Meta-World's random-rollout goals with ``horizon``, ``noise_std`` or
      ``env_kwargs`` overridden (the same file name as ``"auto"``);
    * ``"active"``: for object tasks (push), where after some resets the object slides a few cm
      on its own: 3x the rollout goals (60-step rollouts unless ``horizon`` says otherwise), of
      which the first ``num_goals`` that zero actions do *not* reach within ``check.steps``
      are kept, so fewer may come back (``..._active.pt``);
    * ``"maze"``: PointMaze goals at the centre of a free cell ``cells[0]``-``cells[1]`` cells
      along the maze from the seeded start (:func:`maze_goals`; ``..._cells{a}-{b}.pt``).

    Args:
        run_dir: the run folder.
        task: task id (checked against the file's).
        num_goals: how many goals.
        seed: seed of the goals (held out from the data's).
        kind: see above.
        cells: ``"maze"``: the shortest and longest path to the goal, in cells.
        horizon: ``"rollout"`` / ``"active"``: steps of the goal-making rollouts.
        noise_std: ``"rollout"`` / ``"active"``: std of their correlated noise.
        env_kwargs: reset overrides of :func:`~torchrl_goalplan.envs.make_env`.
        check: ``"active"``: the zero-action episodes (default 30 steps, 10 envs, seed 0).

    Returns:
        The goals (batch size ``[num_goals]``, fewer for ``"active"``).

    Raises:
        ValueError: if ``kind`` is unknown or the file holds another task's goals.

    Examples:
        >>> import tempfile
        >>> goals = run_test_goals(tempfile.mkdtemp(), "PointMaze_UMaze-v3", 3, seed=0)
        >>> goals["desired_goal"].shape
        torch.Size([3, 2])
    """
    stem = f"test_goals_{task}_n{num_goals}_seed{seed}"
    if kind in ("auto", "rollout"):
        path = Path(run_dir) / f"{stem}.pt"
        kw = {} if kind == "auto" else dict(horizon=horizon, noise_std=noise_std)

        def make() -> TensorDict:
            return generate_test_goals(task, num_goals, seed=seed, **kw, **(env_kwargs or {}))

    elif kind == "active":
        path = Path(run_dir) / f"{stem}_active.pt"

        def make() -> TensorDict:
            return _moving_goals(task, num_goals, seed, horizon, noise_std, env_kwargs, check)

    elif kind == "maze":
        path = Path(run_dir) / f"{stem}_cells{cells[0]}-{cells[1]}.pt"

        def make() -> TensorDict:
            return maze_goals(task, num_goals, seed=seed, min_cells=cells[0], max_cells=cells[1])

    else:
        raise ValueError(f"kind must be 'auto', 'rollout', 'active' or 'maze', got {kind!r}")
    if path.exists():
        return load_test_goals(path, task=task)
    goals = make()
    save_test_goals(goals, path, task=task)
    return goals


def _moving_goals(
    task: str,
    num_goals: int,
    seed: int,
    horizon: int | None,
    noise_std: tuple[float, ...] | None,
    env_kwargs: Mapping[str, Any] | None,
    check: EvalSettings | None,
) -> TensorDict:
    """``run_test_goals(kind="active")``'s goals: rollout goals zero actions do not reach."""
    check = check or EvalSettings(steps=30, num_envs=10)
    check = dataclasses.replace(check, env_kwargs=env_kwargs, success="final")
    pool = generate_test_goals(
        task, 3 * num_goals, seed=seed, horizon=horizon or 60, noise_std=noise_std,
        **(env_kwargs or {}),
    )  # fmt: skip
    passive = evaluate_on_goals(task, pool, _zero_actions, policy_needs_env=True, settings=check)[
        "final_distance"
    ]
    return pool[passive > get_task(task).success_threshold][:num_goals]


def _zero_actions(env: EnvBase) -> Policy:
    """A policy doing nothing (zero actions) in the batched ``env``."""
    zeros = env.action_spec.zero()

    def policy(td: TensorDictBase) -> TensorDictBase:
        td["action"] = zeros.clone()
        return td

    return policy


def maze_goals(
    task: str, num_goals: int, *, seed: int, min_cells: int, max_cells: int
) -> TensorDict:
    """Seeded resets, each with a goal at the centre of a free cell a few cells from the start.

    The start is the env's own seeded reset; the goal cell is drawn (with a generator seeded by
    the reset seed) among the free cells whose shortest path from the start cell is between
    ``min_cells`` and ``max_cells`` cells long. Resets without such a cell are skipped.

    Args:
        task: a PointMaze task id.
        num_goals: how many goals.
        seed: seed of the reset seeds.
        min_cells: shortest allowed path, in cells.
        max_cells: longest allowed path, in cells.

    Returns:
        The goals (batch size ``[num_goals]``): ``reset_seed``, ``desired_goal``,
        ``start_achieved_goal``, as :func:`~torchrl_goalplan.envs.generate_test_goals`.

    Raises:
        RuntimeError: if fewer than ``num_goals`` of ``20 * num_goals`` resets had such a cell.

    Examples:
        >>> goals = maze_goals("PointMaze_UMaze-v3", 2, seed=0, min_cells=1, max_cells=3)
        >>> goals["desired_goal"].shape
        torch.Size([2, 2])
    """
    env = make_goal_env(get_task(task))
    try:
        geometry = MazeGeometry.from_env(env)
        seeds = np.random.SeedSequence(seed).generate_state(num_goals * 20, dtype=np.uint32)
        rows: dict[str, list] = {"reset_seed": [], "desired_goal": [], "start_achieved_goal": []}
        for s in seeds:
            obs, _ = env.reset(seed=int(s))
            start = torch.as_tensor(obs["achieved_goal"], dtype=torch.float32)
            dist = geometry.distance[:, int(geometry.cell_index(start))]
            ok = ((dist >= min_cells) & (dist <= max_cells)).nonzero()
            if ok.numel() == 0:
                continue
            pick = int(ok[np.random.default_rng(int(s)).integers(ok.shape[0]), 0])
            rows["reset_seed"].append(int(s))
            rows["desired_goal"].append(geometry.centers[pick])
            rows["start_achieved_goal"].append(start)
            if len(rows["reset_seed"]) == num_goals:
                break
    finally:
        env.close()
    if len(rows["reset_seed"]) < num_goals:
        raise RuntimeError(
            f"only {len(rows['reset_seed'])} of {num_goals * 20} resets of {task} have a free cell "
            f"{min_cells}-{max_cells} cells away"
        )
    return TensorDict(
        {
            "reset_seed": torch.tensor(rows["reset_seed"], dtype=torch.int64),
            "desired_goal": torch.stack(rows["desired_goal"]),
            "start_achieved_goal": torch.stack(rows["start_achieved_goal"]),
        },
        batch_size=[num_goals],
    )


# ----------------------------------------------------------------------------------- the runner
def run_episodes(
    env: EnvBase,
    policy: Policy,
    steps: int,
    *,
    stop_at_success: bool = False,
    stop_when_all_done: bool = False,
    device: str | torch.device | None = None,
) -> dict[str, Any]:
    """One episode in each env of a batched ``env``: the step loop of every evaluation.

    Without ``stop_at_success`` the loop is :meth:`~torchrl.envs.EnvBase.rollout`'s
    (``break_when_any_done=False``): the policy sees the whole batch at every step and writes
    into it. With it, envs that succeeded get zero actions and only the others are handed to the
    policy (a copy of their rows), except for an open-loop policy (``replan_every > 1``, or
    one wrapping such a policy under ``.policy``), which keeps one plan per env and sees every
    env, in order. The open-loop levels are reset first.

    Args:
        env: a batched env (batch size ``[n]``); ``"success"`` and ``"achieved_goal"`` /
            ``"desired_goal"`` are read when the env has them.
        policy: a TensorDict policy (reads the env's keys, writes ``"action"``).
        steps: the most steps per episode.
        stop_at_success: see above; the loop ends when every env has succeeded.
        stop_when_all_done: end the loop once every env has been ``done`` once (reward tasks).
        device: where the policy runs (``None``: the env's device).

    Returns:
        ``reached`` (bool, per env: success at any step; all ``False`` without a success key),
        ``steps_to_success`` (first step of success, ``-1``: none), ``return`` (sum of rewards
        up to the first ``done`` included), ``length`` (steps up to the first ``done``),
        ``first_desired_goal`` and ``final_achieved_goal`` (``None`` without goals),
        ``decisions`` (envs the policy was asked for, summed over steps) and
        ``policy_seconds``.

    Raises:
        ValueError: if ``steps < 1``.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    td = env.reset()
    n = td.batch_size[0]
    open_loop = _reset_open_loop(policy)
    reached = torch.zeros(n, dtype=torch.bool)
    first = torch.full((n,), -1, dtype=torch.long)
    rewards, alive_steps = [], []  # summed at the end, as a rollout's rewards are
    alive = torch.ones(n, dtype=torch.bool)
    has_goal = "desired_goal" in td.keys()
    first_goal = td["desired_goal"].clone() if has_goal else None
    final_achieved = None
    action_shape = env.action_spec.shape[1:]
    decisions, t_policy = torch.zeros((), dtype=torch.long), 0.0  # summed here, read once
    for t in range(steps):
        t0 = time.perf_counter()
        if stop_at_success:
            active = ~reached
            rows = slice(None) if open_loop else active
            sub = td[rows].clone()
            out = policy(sub if device is None else sub.to(device))
            action = torch.zeros(n, *action_shape)
            action[active] = out["action"].to(action.device, action.dtype)[active[rows]]
            td["action"] = action
            decisions += active.sum()
        elif device is None or torch.device(device) == td.device:
            td.update(policy(td))
            decisions += n
        else:
            td["action"] = policy(td.to(device))["action"].to(td.device)
            decisions += n
        t_policy += time.perf_counter() - t0
        if t == steps - 1:
            td = env.step(td)
            nxt, td_next = td["next"], None
        else:
            td, td_next = env.step_and_maybe_reset(td)
            nxt = td["next"]
        rewards.append(nxt["reward"].reshape(n))
        alive_steps.append(alive.clone())
        if "success" in nxt.keys():
            hit = nxt["success"].reshape(n).bool() & ~reached
            first[hit] = t + 1
            reached |= hit
        if has_goal:
            final_achieved = nxt["achieved_goal"]
        alive &= ~nxt["done"].reshape(n)
        if td_next is None:
            break
        td = td_next
        if (stop_at_success and bool(reached.all())) or (stop_when_all_done and not alive.any()):
            break
    alive_t = torch.stack(alive_steps, 1)
    return {
        "reached": reached,
        "steps_to_success": first,
        "return": (torch.stack(rewards, 1) * alive_t).sum(1),
        "length": alive_t.sum(1),
        "first_desired_goal": first_goal,
        "final_achieved_goal": final_achieved,
        "decisions": int(decisions),
        "policy_seconds": t_policy,
    }


def _reset_open_loop(policy: Any) -> bool:
    """Reset every open-loop level of ``policy`` (itself and the policies it wraps).

    Returns:
        Whether a level is open-loop (``replan_every > 1``): such a policy keeps one plan per
        env and must see every env, in order.
    """
    open_loop = False
    while policy is not None:
        if getattr(policy, "replan_every", 1) > 1:
            open_loop = True
            policy.reset()
        policy = getattr(policy, "policy", None)
    return open_loop


def _goal_env(task: str, goals: TensorDictBase, m: int, settings: EvalSettings) -> EnvBase:
    """The batched env of :func:`evaluate_on_goals`: env ``i`` runs goals ``i, i + m, ...``."""
    kwargs = dict(settings.env_kwargs or {})
    if settings.parallel and m > 1:
        return ParallelEnv(
            m,
            [  # partials, not lambdas: ParallelEnv pickles them without building an env here
                functools.partial(
                    make_env,
                    task,
                    seed=settings.seed + i,
                    max_episode_steps=settings.steps,
                    test_goals=goals,
                    test_goal_offset=i,
                    test_goal_stride=m,
                    **kwargs,
                )  # fmt: skip
                for i in range(m)
            ],
        )
    # one vector env: the same episodes as a SerialEnv of those envs (tested), faster
    return make_env(
        task, seed=settings.seed, num_envs=m, max_episode_steps=settings.steps,
        test_goals=goals, **kwargs,
    )  # fmt: skip


def evaluate_on_goals(
    task: str,
    goals: TensorDictBase,
    policy: Policy | PolicyFactory,
    *,
    num_envs: int | None = None,
    steps: int | None = None,
    seed: int = 0,
    policy_needs_env: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    parallel: bool = False,
    settings: EvalSettings | None = None,
) -> dict[str, Any]:
    """Run one episode per test goal, ``num_envs`` episodes at a time.

    Env ``i`` of the batch runs goals ``i, i + num_envs, ...`` (the env factory's
    ``test_goal_offset`` / ``test_goal_stride``), so every goal runs exactly once; the goal
    order is checked.

    Args:
        task: task id.
        goals: the test goals (:func:`run_test_goals`).
        policy: a TensorDict policy, or with ``policy_needs_env`` a factory
            ``policy(env) -> policy`` (a planner built on the batched env's specs).
        num_envs: envs stepped together (a divisor of the goal count is used; ``None``: all).
        steps: steps per episode.
        seed: seed of the envs.
        policy_needs_env: ``policy`` is a factory.
        env_kwargs: more keyword arguments of :func:`~torchrl_goalplan.envs.make_env`.
        parallel: step the envs in worker processes (:class:`EvalSettings`).
        settings: all of the above at once (then ``num_envs``, ``steps``, ``seed``,
            ``env_kwargs`` and ``parallel`` must be left out), with the success definition,
            ``stop_at_success`` and the policy's device.

    Returns:
        Per goal: ``success`` (bool, by ``settings.success``), ``reached`` (bool, at any step),
        ``steps_to_success`` (``-1``: never), ``final_distance``, ``return``; and ``seconds``
        (wall time), ``decisions_per_s`` (policy decisions per second of policy time); with
        goals that name their task (OGBench's, ``task_id``), ``task_id`` too.

    Raises:
        ValueError: if ``settings`` is given together with the separate arguments, or neither
            gives ``steps``.
        RuntimeError: if the envs did not run the test goals in order.
    """
    if settings is None:
        if steps is None:
            raise ValueError("evaluate_on_goals needs steps (or settings)")
        settings = EvalSettings(
            steps=steps, num_envs=num_envs, seed=seed, env_kwargs=env_kwargs, parallel=parallel
        )
    elif steps is not None or num_envs is not None or env_kwargs is not None or parallel or seed:
        raise ValueError(
            "pass either settings or num_envs/steps/seed/env_kwargs/parallel, not both"
        )
    n = goals.shape[0]
    wanted = min(settings.num_envs or n, n)
    m = max(d for d in range(1, wanted + 1) if n % d == 0)
    env = _goal_env(task, goals, m, settings)
    spec = get_task(task)
    if policy_needs_env:
        policy = policy(env)
    batches: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            for k in range(n // m):
                out = run_episodes(
                    env, policy, settings.steps, stop_at_success=settings.stop_at_success,
                    device=settings.device,
                )  # fmt: skip
                expected = goals["desired_goal"][k * m : (k + 1) * m]
                if not torch.allclose(out["first_desired_goal"], expected):
                    raise RuntimeError(
                        f"the envs did not run the test goals in order: batch {k} started at "
                        f"{out['first_desired_goal'].tolist()}, expected {expected.tolist()}"
                    )
                out["final_distance"] = (out["final_achieved_goal"] - expected).norm(dim=-1)
                batches.append(out)
    finally:
        env.close()
    seconds = time.perf_counter() - t0
    reached = torch.cat([b["reached"] for b in batches])
    final = torch.cat([b["final_distance"] for b in batches])
    kind = settings.success
    if kind == "auto":  # OGBench's evaluation ends an episode at the goal: success = reached
        kind = "any" if spec.test_goal_method == "tasks" else "final"
    policy_seconds = sum(b["policy_seconds"] for b in batches)
    result: dict[str, Any] = {
        "success": reached if kind == "any" else final <= spec.success_threshold,
        "reached": reached,
        "steps_to_success": torch.cat([b["steps_to_success"] for b in batches]),
        "final_distance": final,
        "return": torch.cat([b["return"] for b in batches]),
        "seconds": seconds,
        "decisions_per_s": sum(b["decisions"] for b in batches) / max(policy_seconds, 1e-9),
    }
    if "task_id" in goals.keys():
        result["task_id"] = goals["task_id"].reshape(n)
    return result


@contextlib.contextmanager
def eval_mode(modules: Iterable[torch.nn.Module]) -> Iterator[None]:
    """Modules in eval mode inside the block; each gets its own training flag back after.

    Examples:
        >>> net = torch.nn.Linear(2, 2)
        >>> with eval_mode([net]):
        ...     net.training
        False
        >>> net.training
        True
    """
    modules = [m for m in modules if m is not None]
    flags = [m.training for m in modules]
    for m in modules:
        m.eval()
    try:
        yield
    finally:
        for m, flag in zip(modules, flags, strict=True):
            m.train(flag)


def evaluate_methods(
    methods: Mapping[str, PolicyFactory],
    task: str,
    goals: TensorDictBase,
    settings: EvalSettings,
    *,
    modules: Iterable[torch.nn.Module] = (),
    row: Callable[[str, Mapping[str, Any]], dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Every method on the same test goals and episodes, one result row each.

    Torch is seeded with ``settings.seed`` before each method, so a method's result does not
    depend on the methods evaluated before it. Inside a ``with``
    :func:`~torchrl_goalplan.recipes.waypoints.waypoint_evaluation` block every policy is
    wrapped in its waypoint planner.

    Args:
        methods: method name -> policy factory ``make_policy(env)`` (the batched env).
        task: task id.
        goals: the test goals.
        settings: how the episodes run.
        modules: networks put in eval mode for the evaluation (their flags are restored).
        row: ``row(method, result)`` -> result row (default :func:`success_row`).

    Returns:
        One row per method, in ``methods``' order.
    """
    row = row or success_row
    rows = []
    with eval_mode(modules):
        for name, make_policy in methods.items():
            torch.manual_seed(settings.seed)
            result = evaluate_on_goals(
                task, goals, functools.partial(_wrapped, make_policy), policy_needs_env=True,
                settings=settings,
            )  # fmt: skip
            rows.append(row(name, result))
    return rows


def _wrapped(make_policy: PolicyFactory, env: EnvBase) -> Policy:
    """``make_policy(env)`` inside the wrappers of :data:`_POLICY_WRAPPERS` (e.g. waypoints)."""
    policy = make_policy(env)
    for wrap in _POLICY_WRAPPERS:
        policy = wrap(policy)
    return policy


def evaluate_recipe(recipe: Any, methods: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """A recipe's methods on its test goals, through its evaluation contract.

    The recipe provides ``methods`` (the default list), ``test_goals()``,
    ``eval_settings()``, ``make_policy(method, env)``, ``eval_modules()`` and
    ``result_row(method, result)``
    (:class:`~torchrl_goalplan.recipes.engine.Recipe` has the defaults).

    Args:
        recipe: a built (or restored) recipe.
        methods: a subset of its methods (default: all of ``recipe.methods``).

    Returns:
        One row per method.

    Raises:
        ValueError: if a method is not one of the recipe's.
    """
    names = tuple(recipe.methods if methods is None else methods)
    unknown = [m for m in names if m not in recipe.methods]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; this run has {list(recipe.methods)}")
    factories = {m: functools.partial(recipe.make_policy, m) for m in names}
    return evaluate_methods(
        factories, recipe.cfg.task, recipe.test_goals(), recipe.eval_settings(),
        modules=recipe.eval_modules(), row=recipe.result_row,
    )  # fmt: skip


def success_row(method: str, result: Mapping[str, Any], **extra: Any) -> dict[str, Any]:
    """A result row: successes, episodes, rate with its Wilson 95% interval, means.

    Args:
        method: the method's name.
        result: from :func:`evaluate_on_goals`.
        **extra: more columns.

    Returns:
        The row (plain Python values): ``successes``, ``episodes``, ``success_rate``,
        ``ci95_low`` / ``ci95_high``, ``mean_final_distance``, the return's mean, std and
        95% interval, ``eval_seconds``; with ``reached`` (successes at any step),
        ``mean_steps_to_success`` (``None`` without a success), ``decisions_per_s`` and
        ``success_per_goal`` (0/1) when the result has them; with ``per_task``
        (``{task: [successes, episodes]}``) when it has ``task_id`` (OGBench's tasks).

    Examples:
        >>> result = {"success": torch.tensor([True, False, True, True]),
        ...           "final_distance": torch.zeros(4), "return": torch.ones(4),
        ...           "seconds": 1.0, "task_id": torch.tensor([1, 2, 1, 2])}
        >>> row = success_row("gcbc", result)
        >>> row["successes"], row["per_task"]
        (3, {'1': [2, 2], '2': [1, 2]})
    """
    success = result["success"]
    succ, n = int(success.sum()), int(success.numel())
    lo, hi = wilson_interval(succ, n)
    returns = result["return"].double()
    ret_mean, ret_lo, ret_hi = mean_confidence_interval(returns.tolist())
    more: dict[str, Any] = {}
    if result.get("reached") is not None:
        more["reached"] = int(result["reached"].sum())
    if result.get("steps_to_success") is not None:
        steps = result["steps_to_success"][success & (result["steps_to_success"] > 0)]
        more["mean_steps_to_success"] = float(steps.float().mean()) if steps.numel() else None
    if result.get("decisions_per_s") is not None:
        more["decisions_per_s"] = float(result["decisions_per_s"])
    more["success_per_goal"] = success.int().tolist()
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
        **more,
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

    Args:
        rows: the result rows.

    Returns:
        The table.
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
