"""Cross-breeds: the three papers' parts recombined, on the same data and the same test goals.

Given runs of the ``mbold``, ``goplan`` and (optionally) ``tap-goal`` recipes trained on one
dataset of one task, :func:`evaluate_crossbreeds` evaluates, on one set of fixed test goals and
through the engine's one runner (methods taken from several runs:
:func:`~torchrl_goalplan.recipes.evaluation.evaluate_methods`):

* the originals: ``MBOLD`` (CEM through MBOLD's state predictor, scored by its learned
  distance), ``GOPlan`` (GOPlan's planner with the finetuned prior and the ensemble, 0/1
  reward: the recipe's ``GOPlan2``) and ``TAP`` (latent beam search scored by the decoded return);
* ``GOPlan+distance``: GOPlan's planner whose rollouts are scored by MBOLD's learned distance of
  their last state (:class:`~torchrl_goalplan.planners.LearnedDistanceCost`) instead of the 0/1
  reward;
* ``TAP+distance``: TAP's beam search scored by MBOLD's learned distance of the last decoded state
  (:class:`DecodedCostScore`): a TAP-distance that needs no goal coordinates;
* ``CEM+ensemble+value``: CEM over GOPlan's dynamics ensemble with GOPlan's goal value as the
  cost (:class:`~torchrl_goalplan.planners.GoalValueCost`).

None of these combinations is in the papers; each planner keeps its recipe's settings (CEM:
MBOLD's, GOPlan's planner: GOPlan's, beam search: the TAP run's).

``torchrl-goalplan crossbreed --mbold RUN --goplan RUN [--tap RUN] --out DIR`` runs it and writes
``results.json`` / ``results.md`` to ``DIR`` (so ``torchrl-goalplan aggregate`` pools seeds).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_goalplan.planners import GoalValueCost, GOPlanPlanner, LearnedDistanceCost
from torchrl_goalplan.recipes.evaluation import EvalSettings, evaluate_methods, run_test_goals
from torchrl_goalplan.recipes.mbold import make_cem_planner
from torchrl_goalplan.recipes.tap.data import standardizer
from torchrl_goalplan.training import atomic_write_text, wilson_interval

__all__ = [
    "DecodedCostScore",
    "crossbreed_policies",
    "evaluate_crossbreeds",
    "results_table",
    "run_command",
]

ORIGINALS = ("MBOLD", "GOPlan", "TAP")
CROSSES = ("GOPlan+distance", "TAP+distance", "CEM+ensemble+value")


class DecodedCostScore(nn.Module):
    """``-cost(states, goal)`` on TAP's standardised decoded trajectories, de-standardised first.

    The goal-conditioned TAP recipe plans on standardised observations and goals; a cost learned
    on raw states (MBOLD's distance) needs them back in raw units.

    Args:
        cost: a planning cost ``cost(states (M, T, D), goal (M, G)) -> (M,)`` on raw states.
        stats: the TAP run's ``{obs, goal}_{mean, std}``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_goalplan.planners import LastStateMSECost
        >>> stats = {"obs_mean": torch.zeros(2), "obs_std": torch.full((2,), 2.0),
        ...          "goal_mean": torch.zeros(2), "goal_std": torch.ones(2)}
        >>> traj = TensorDict({"observation": torch.ones(1, 3, 2),
        ...                    "goal": torch.full((1, 3, 2), 2.0)}, [1, 3])
        >>> DecodedCostScore(LastStateMSECost(), stats)(traj)   # raw last state (2, 2) = goal
        tensor([-0.])
    """

    def __init__(self, cost: Callable, stats: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.cost = cost
        self.stats = stats
        self.observation_norm = standardizer(stats, "obs")
        self.goal_norm = standardizer(stats, "goal")

    def forward(self, trajectory: TensorDictBase) -> torch.Tensor:
        """``(M,)`` scores of ``[M, T]`` decoded trajectories."""
        obs = trajectory["observation"]
        raw = self.observation_norm.to(obs.device).inverse(obs)
        goal = self.goal_norm.to(obs.device).inverse(trajectory["goal"][:, 0])
        return -self.cost(raw, goal)


def _check_same_task(runs: dict[str, Any]) -> str:
    tasks = {name: r.cfg.task for name, r in runs.items()}
    if len(set(tasks.values())) != 1:
        raise ValueError(f"the runs are on different tasks: {tasks}")
    roots = {}
    for name, r in runs.items():  # each recipe's own default folder when none was given
        root = getattr(r.cfg, "dataset_path", None) or r.cfg.dataset_root or r.run_dir / "dataset"
        roots[name] = str(Path(root).resolve())
    if len(set(roots.values())) > 1:
        raise ValueError(f"the runs were trained on different datasets: {roots}")
    return next(iter(tasks.values()))


def crossbreed_policies(
    mbold: Any, goplan: Any, tap: Any | None = None
) -> dict[str, Callable[[Any], Any]]:
    """The evaluated methods, as factories ``policy(env) -> TensorDict policy``.

    Args:
        mbold: a restored ``mbold`` recipe (:func:`~torchrl_goalplan.recipes.load_run`).
        goplan: a restored ``goplan`` recipe.
        tap: a restored ``tap-goal`` recipe, or ``None`` (no TAP rows).

    Returns:
        Method name -> factory, in the order of the results table.
    """
    distance = LearnedDistanceCost(mbold.distance_loss)
    goplan.finetuned.deterministic = False  # stochastic proposals for the planner

    def goplan_with(**kw: Any) -> Any:
        planner = goplan.make_planner(goplan.finetuned)
        if kw:
            cfg = goplan.cfg
            planner = GOPlanPlanner(
                goplan.finetuned, goplan.dynamics, action_spec=planner.action_spec,
                num_candidates=cfg.num_candidates, num_copies=cfg.num_copies,
                horizon=cfg.horizon, kappa=cfg.kappa, **kw,
            )  # fmt: skip
        return planner

    methods: dict[str, Callable[[Any], Any]] = {
        "MBOLD": lambda env: mbold.make_policy("cem_distance", env),
        "GOPlan": lambda env: goplan_with(),
    }
    if tap is not None:
        methods["TAP"] = lambda env: tap.make_planner("TAP")
    methods["GOPlan+distance"] = lambda env: goplan_with(cost=distance)
    if tap is not None:
        methods["TAP+distance"] = lambda env: tap.make_planner(
            "TAP", score=DecodedCostScore(distance, tap.stats)
        )
    methods["CEM+ensemble+value"] = lambda env: make_cem_planner(
        goplan.dynamics,
        GoalValueCost(goplan.value),
        env,
        mbold.cfg,
        init_std=mbold.cfg.cem_init_std,
    )
    return methods


def evaluate_crossbreeds(
    mbold: Any,
    goplan: Any,
    tap: Any | None = None,
    *,
    num_goals: int = 25,
    goal_seed: int = 2000,
    eval_steps: int | None = None,
    eval_envs: int = 5,
    seed: int = 0,
    out_dir: str | Path,
    methods: Sequence[str] | None = None,
    goals_kind: str = "env",
) -> list[dict[str, Any]]:
    """Every method of :func:`crossbreed_policies` on the same fixed test goals.

    Args:
        mbold: a restored ``mbold`` recipe.
        goplan: a restored ``goplan`` recipe on the same task and dataset.
        tap: a restored ``tap-goal`` recipe on them too, or ``None``.

    Keyword Args:
        num_goals: test goals (one episode each).
        goal_seed: seed of the test goals (held out from the data's).
        eval_steps: steps per test episode (default: the GOPlan run's episode length).
        eval_envs: envs stepped together.
        seed: seed of the envs and the planners.
        out_dir: where the test goals and the results are written.
        methods: a subset of the methods (default: all available).
        goals_kind: ``"env"``: the env's own seeded goals
            (:func:`~torchrl_goalplan.recipes.evaluation.run_test_goals`); ``"maze"``: PointMaze
            goals 2-4 cells along the maze from the start (the ``tap-goal`` recipe's).

    Returns:
        One :func:`~torchrl_goalplan.recipes.evaluation.success_row` per method (success at
        the last step), with ``reached`` (episodes that reached the goal at any step, the
        ``tap-goal`` recipe's measure) and the wall time ``eval_seconds``.

    Raises:
        ValueError: if the runs are on different tasks or datasets, or a method is unknown.
    """
    runs = {"mbold": mbold, "goplan": goplan, **({"tap": tap} if tap is not None else {})}
    task = _check_same_task(runs)
    available = crossbreed_policies(mbold, goplan, tap)
    chosen = list(available) if methods is None else list(methods)
    unknown = [m for m in chosen if m not in available]
    if unknown:
        raise ValueError(f"unknown or unavailable methods {unknown}; available: {list(available)}")
    if goals_kind not in ("env", "maze"):
        raise ValueError(f"goals_kind must be 'env' or 'maze', got {goals_kind!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    goals = run_test_goals(
        out, task, num_goals, goal_seed, kind="maze" if goals_kind == "maze" else "auto"
    )
    modules = [mbold.distance_loss, mbold.predictor, goplan.finetuned, goplan.dynamics]
    modules += [goplan.value] + (list(tap.modules.values()) if tap is not None else [])
    settings = EvalSettings(
        steps=int(eval_steps or goplan.cfg.episode_steps), num_envs=eval_envs, seed=seed
    )
    return evaluate_methods(
        {name: available[name] for name in chosen}, task, goals, settings, modules=modules
    )


def results_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`evaluate_crossbreeds` as markdown, with Wilson 95% intervals.

    Args:
        rows: the result rows.

    Returns:
        The table: goal reached at any step, success at the last step, wall time.
    """
    lines = [
        "| method | reached (any step) | 95% interval | success (last step) | 95% interval "
        "| mean final distance | eval s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        n, hit = r["episodes"], r["reached"]
        lo, hi = wilson_interval(hit, n)
        lines.append(
            f"| {r['method']} | {100 * hit / max(n, 1):.1f}% ({hit}/{n}) | [{100 * lo:.1f}, "
            f"{100 * hi:.1f}] | {100 * r['success_rate']:.1f}% ({r['successes']}/{n}) | "
            f"[{100 * r['ci95_low']:.1f}, {100 * r['ci95_high']:.1f}] | "
            f"{r['mean_final_distance']:.3f} | {r['eval_seconds']:.0f} |"
        )
    return "\n".join(lines)


def run_command(argv: Sequence[str] | None = None) -> str:
    """``torchrl-goalplan crossbreed``: load the runs, evaluate, write ``results.{json,md}``.

    Args:
        argv: the command's arguments (``--help`` lists them).

    Returns:
        The results table (markdown), which the command prints.

    Raises:
        ValueError: if a run is of the wrong recipe, or the runs do not share task and data.
    """
    from torchrl_goalplan.recipes import load_run

    parser = argparse.ArgumentParser(
        prog="torchrl-goalplan crossbreed", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--mbold", required=True, help="run folder of `train mbold`")
    parser.add_argument("--goplan", required=True, help="run folder of `train goplan`")
    parser.add_argument("--tap", default=None, help="run folder of `train tap-goal` (optional)")
    parser.add_argument("--out", required=True, help="folder for the goals and the results")
    parser.add_argument("--num-goals", type=int, default=25)
    parser.add_argument("--goal-seed", type=int, default=2000)
    parser.add_argument("--eval-steps", type=int, default=None)
    parser.add_argument("--eval-envs", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", default=None)
    parser.add_argument(
        "--goals",
        choices=("env", "maze"),
        default="env",
        help="env: the env's own goals; maze: PointMaze goals 2-4 cells away",
    )
    args = parser.parse_args(argv)
    mbold, goplan = load_run(args.mbold), load_run(args.goplan)
    tap = load_run(args.tap) if args.tap else None
    for name, run, expected in (("mbold", mbold, "mbold"), ("goplan", goplan, "goplan"),
                                ("tap", tap, "tap-goal")):  # fmt: skip
        if run is not None and run.name != expected:
            raise ValueError(f"--{name} is a {run.name!r} run, not a {expected!r} one")
    rows = evaluate_crossbreeds(
        mbold, goplan, tap, num_goals=args.num_goals, goal_seed=args.goal_seed,
        eval_steps=args.eval_steps, eval_envs=args.eval_envs, seed=args.seed, out_dir=args.out,
        methods=args.methods, goals_kind=args.goals,
    )  # fmt: skip
    out = Path(args.out)
    atomic_write_text(json.dumps(rows, indent=2) + "\n", out / "results.json")
    table = results_table(rows)
    atomic_write_text(table + "\n", out / "results.md")
    return table
