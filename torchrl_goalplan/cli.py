"""The ``torchrl-goalplan`` command: train a recipe, evaluate or aggregate runs, collect data.

::

    torchrl-goalplan recipes                                  # the recipes and their presets
    torchrl-goalplan train gcbc --help                        # every field, its doc and default
    torchrl-goalplan train gcbc --preset quick --seed 1 --run-dir outputs/gcbc_s1
    torchrl-goalplan train gcbc --config my.yaml --lr 1e-3    # YAML, then --key value overrides
    torchrl-goalplan eval outputs/gcbc_s1                     # re-evaluate a run's checkpoint
    torchrl-goalplan eval outputs/gcbc_s1 --last 3            # the 3 newest kept, and their mean
    torchrl-goalplan aggregate outputs/gcbc_s*                # pool runs' results over seeds
    torchrl-goalplan collect --env FetchReach-v4 ...          # the LeRobot collector
    torchrl-goalplan convert data/x.npz data/x_lerobot        # OGBench .npz <-> LeRobot folder
    torchrl-goalplan crossbreed --mbold RUN --goplan RUN --tap RUN --out DIR  # recombined parts
    torchrun --nproc_per_node 2 -m torchrl_goalplan.cli train gcbc --preset quick  # 2 processes

A run folder holds ``config.yaml`` (the recipe's name and every field), ``checkpoints/``, the
logger's files and, after evaluation, ``results.json`` and ``results.md`` (the newest), with a
copy per evaluated step (``results_step000020000.json``; a step evaluated again with another
outcome keeps the former copy as ``results_step000020000.prev1.json``). Re-running ``train``
with the same run folder resumes from the newest checkpoint; with a larger ``--steps`` it
trains on from there and evaluates again, keeping the earlier step's results.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch  # (import torch before MuJoCo creates a GL context)

from torchrl_goalplan.recipes import RECIPES, get_recipe, load_run
from torchrl_goalplan.recipes.config import ConfigError, parse_overrides
from torchrl_goalplan.recipes.engine import NonFiniteLossError, Recipe, RunDirError, train
from torchrl_goalplan.runs import Preempted, RunInUseError, RunLock
from torchrl_goalplan.training import (
    CheckpointError,
    atomic_write_text,
    mean_confidence_interval,
    wilson_interval,
)

__all__ = ["main"]

USAGE = """usage: torchrl-goalplan {recipes,train,eval,aggregate,collect,reward-data,convert,
                        crossbreed} ...

  recipes                      list the recipes and their presets
  train RECIPE [--preset NAME] [--config FILE.yaml] [--key value ...]
                               train (or resume) a recipe, then evaluate it
  train RECIPE --help          every config field with its type, default and doc
  eval RUN_DIR [--step N]      evaluate a run's newest checkpoint again (or its kept step N)
  eval RUN_DIR --last K        each of the K newest kept checkpoints and their mean (OGBench: 3)
  eval RUN_DIR --waypoints {oracle,euclidean,run} [--graph-nodes N] [--reach R] ...
                               every method with waypoints over a graph of the run's dataset
  aggregate RUN_DIR ...        pool the runs' results (mean and 95% interval over runs)
  collect ...                  collect a LeRobot dataset (see `collect --help`)
  reward-data ...              SAC replay + random episodes of a reward task (TAP's data)
  convert SRC DST [--task NAME] [--fps N] [--overwrite]
                               an OGBench .npz dataset to a LeRobot v3.0 folder, or back
  crossbreed ...               the papers' planners with each other's models and costs, on the
                               same goals (see `crossbreed --help`)
"""


def _write_results(
    recipe: Recipe, rows: list[dict[str, Any]], newest: bool = True, stem: str = "results"
) -> str:
    """``results.json`` / ``results.md`` (the newest evaluation), and a copy named by the step.

    The copies keep every evaluated step: a run continued to more ``--steps`` rewrites
    ``results.json`` but not ``results_step000020000.json``. An older kept checkpoint
    (``eval --step``) writes only its step's copy (``newest=False``). A step evaluated again
    with a different outcome (other code, another machine) keeps the former copy too, renamed
    ``results_step000020000.prev1.json`` (``prev2``, ... for later ones) with its ``.md``.
    """
    run_dir = recipe.run_dir
    table = recipe.results_table(rows)
    text = json.dumps(rows, indent=2) + "\n"
    step_stem = f"{stem}_step{recipe.step:09d}"
    _keep_former(run_dir, step_stem, rows)
    stems = [stem] if newest else []
    for stem in (*stems, step_stem):
        atomic_write_text(text, run_dir / f"{stem}.json")
        atomic_write_text(table + "\n", run_dir / f"{stem}.md")
    return table


def _keep_former(run_dir: Path, stem: str, rows: list[dict[str, Any]]) -> None:
    """Renames ``stem.json`` / ``.md`` to the first free ``stem.prevK`` if its outcome differs.

    Timings (keys ending in ``seconds`` or ``_per_s``) are not part of the outcome; other numbers
    compare to a relative ``1e-6``. A former file that is not valid JSON is kept as well.
    """
    former = run_dir / f"{stem}.json"
    if not former.is_file():
        return
    try:
        if _same_outcome(json.loads(former.read_text()), rows):
            return
    except json.JSONDecodeError:
        pass
    k = 1
    while (run_dir / f"{stem}.prev{k}.json").exists():
        k += 1
    for suffix in (".md", ".json"):  # the .json last: its presence marks a kept pair
        path = run_dir / f"{stem}{suffix}"
        if path.is_file():
            path.rename(run_dir / f"{stem}.prev{k}{suffix}")


def _same_outcome(a: Any, b: Any) -> bool:
    """``a == b`` for results rows, but for timings and float round-off."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = {k for k in a.keys() | b.keys() if not str(k).endswith(("seconds", "_per_s"))}
        return all(k in a and k in b and _same_outcome(a[k], b[k]) for k in keys)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_outcome(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return (
            isinstance(a, int | float)
            and isinstance(b, int | float)
            and (math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-12))
        )
    return a == b


def _train(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print(f"train needs a recipe: one of {sorted(RECIPES)}", file=sys.stderr)
        return 2
    recipe_cls = get_recipe(argv[0])
    rest = argv[1:]
    if "--help" in rest or "-h" in rest:
        print(f"torchrl-goalplan train {recipe_cls.name} [--preset NAME] [--config FILE] ...\n")
        print((recipe_cls.__doc__ or "").strip().splitlines()[0] + "\n")
        print(recipe_cls.config_cls.help_text())
        return 0
    values = parse_overrides(rest)
    preset = values.pop("preset", [None])[0]
    config = values.pop("config", [None])[0]
    stop_after = values.pop("stop_after", [None])[0]
    cfg = recipe_cls.config_cls.from_sources(preset=preset, yaml_path=config, overrides=values)
    recipe = recipe_cls(cfg)
    # train() locks the run folder itself; the command holds the lock over the evaluation too
    # (under torchrun rank 0 alone: the lock names one process)
    lock = RunLock(recipe.run_dir) if int(os.environ.get("RANK", "0")) == 0 else None
    try:
        if lock is not None:
            lock.acquire()
        recipe = train(recipe, stop_after=None if stop_after is None else int(stop_after))
        if not recipe.world.is_main:  # under torchrun rank 0 alone evaluates and writes results
            return 0
        if recipe.step >= recipe.cfg.steps > 0:
            rows = recipe.evaluate()
            if rows:
                print(_write_results(recipe, rows))
        else:
            print(f"stopped at step {recipe.step} of {recipe.cfg.steps}; run again to resume")
    finally:
        if lock is not None:
            lock.release()
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    return 0


def _eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="torchrl-goalplan eval",
        usage="torchrl-goalplan eval RUN_DIR [--step N] [--last K] "
        "[--waypoints {oracle,euclidean,run}] "
        "[--graph-nodes N] [--graph-distance-run RUN [RUN ...]] [--reach R] [--max-edge L] "
        "[--replan-every K] [--graph-method M] [--graph-speed-bound {prune,floor}] "
        "[--methods M [M ...]]",
        description="Evaluate a run's newest (or a kept) checkpoint again; with --waypoints, "
        "every method with its goals rewritten by waypoints on a graph of the run's dataset.",
    )
    p.add_argument("run_dir", help="the run folder")
    p.add_argument("--step", type=int, default=None, help="a kept checkpoint's step")
    p.add_argument(
        "--methods",
        nargs="+",
        default=None,
        metavar="M",
        help="evaluate these of the recipe's methods instead of the run's own (its config's "
        "methods); the results go to files named after them (results_methods-M1-M2...)",
    )
    p.add_argument(
        "--last",
        type=int,
        default=None,
        metavar="K",
        help="evaluate each of the K newest kept checkpoints and their mean (OGBench: 3); "
        "the run must keep >= K (keep_checkpoints)",
    )
    p.add_argument(
        "--waypoints",
        choices=("oracle", "euclidean", "run"),
        default=None,
        help="the graph's distance: the maze's true one, the straight line, or another run's "
        "learned distance (--graph-distance-run)",
    )
    p.add_argument("--graph-nodes", type=int, default=1000, help="graph nodes (default 1000)")
    p.add_argument(
        "--graph-distance-run",
        nargs="+",
        default=[],
        metavar="RUN",
        help="run whose learned distance to use; several: the largest of their distances "
        "weighs each edge (SoRB's pessimistic ensemble)",
    )
    p.add_argument("--reach", type=float, default=None, help="farthest waypoint")
    p.add_argument("--max-edge", type=float, default=None, help="longest graph edge")
    p.add_argument("--replan-every", type=int, default=1, help="steps between replans")
    p.add_argument("--graph-method", choices=("dijkstra", "floyd_warshall"), default="dijkstra")
    p.add_argument(
        "--graph-speed-bound",
        choices=("prune", "floor"),
        default="",
        help="hold a learned distance (--waypoints run) to the dataset's top speed: prune "
        "the pairs that no motion of --max-edge steps could join, or floor every pair by its "
        "straight line at that speed",
    )
    return p


def _waypoint_options(args: argparse.Namespace) -> Any:
    """The ``WaypointOptions`` of the eval arguments, or ``None`` without ``--waypoints``."""
    if args.waypoints is None:
        return None
    from torchrl_goalplan.recipes import waypoints

    return waypoints.WaypointOptions(
        distance=args.waypoints,
        distance_run=tuple(args.graph_distance_run),
        nodes=args.graph_nodes,
        reach=args.reach,
        max_edge_length=args.max_edge,
        replan_every=args.replan_every,
        method=args.graph_method,
        speed_bound=args.graph_speed_bound,
    )


def _evaluate(recipe: Recipe, options: Any, built: Any) -> list[dict[str, Any]]:
    """Every method of ``recipe`` in waypoint planners over ``built``'s graph, with ``options``.

    ``built`` is :func:`_graph`'s ``(graph, check)`` (``None`` without ``--waypoints``).
    """
    if options is None:
        return recipe.evaluate() or []
    from torchrl_goalplan.recipes import waypoints

    graph, check = built
    with waypoints.waypoint_evaluation(graph, options) as planners:
        rows = recipe.evaluate()
    if not rows:
        return []
    if not planners:  # an evaluation of its own, outside the engine's runner
        raise ConfigError(
            f"recipe {recipe.name} does not evaluate through the engine's runner "
            "(recipes.evaluation.evaluate_methods): --waypoints cannot wrap its methods"
        )
    return waypoints.waypoint_rows(rows, options, planners, check)


def _graph(recipe: Recipe, options: Any) -> tuple[Any, dict]:
    """The waypoint graph over the run's dataset, and its distance's check on the data's pairs.

    The graph's picture is written beside the results; the check is ``{}`` but for a learned
    distance (:func:`~torchrl_goalplan.recipes.waypoints.distance_check`).
    """
    from torchrl_goalplan.recipes import waypoints

    data = waypoints.run_dataset(recipe)
    graph = waypoints.build_graph(recipe, options, data)
    picture = recipe.run_dir / f"{waypoints.results_stem(options)}_paths.png"
    waypoints.save_path_picture(graph, recipe.test_goals(), picture)
    return graph, waypoints.distance_check(graph, options, data)


def _stem(options: Any, methods: list[str] | None = None) -> str:
    """The results files' stem: the run's own, the waypoints' and/or the chosen methods'."""
    if options is None:
        stem = "results"
    else:
        from torchrl_goalplan.recipes import waypoints

        stem = waypoints.results_stem(options)
    return stem if methods is None else f"{stem}_methods-{'-'.join(methods)}"


def _eval(argv: list[str]) -> int:
    try:
        args = _eval_parser().parse_args(argv)
    except SystemExit as stop:  # argparse's --help (0) or a usage error (2, message printed)
        return int(stop.code or 0)
    if args.last is not None and args.step is not None:
        print("torchrl-goalplan eval: give --step or --last, not both", file=sys.stderr)
        return 2
    run_dir = args.run_dir
    if not (Path(run_dir) / "config.yaml").is_file():
        load_run(run_dir, args.step)  # raises the reader's error, before any lock file is made
    options = _waypoint_options(args)
    stem = _stem(options, args.methods)
    with RunLock(run_dir):  # evaluation writes results: one writer at a time
        if args.last is not None:
            return _eval_last(Path(run_dir), args.last, options, args.methods)
        recipe = load_run(run_dir, args.step, args.methods)
        rows = _evaluate(recipe, options, None if options is None else _graph(recipe, options))
        if not rows:
            print(f"recipe {recipe.name} has nothing to evaluate")
            return 0
        print(_write_results(recipe, rows, newest=args.step is None, stem=stem))
    return 0


def _eval_last(run_dir: Path, k: int, options: Any, methods: list[str] | None = None) -> int:
    """``eval --last K``: the ``K`` newest kept checkpoints, one by one, and their mean.

    Each checkpoint's rows go to its step's copy (``results_step000004000.json``, or the
    waypoint stem's), as ``eval --step N`` writes them; the combination
    (:func:`~torchrl_goalplan.recipes.checkpoint_mean.mean_over_checkpoints`) to
    ``<stem>_last<K>.json`` / ``.md``. One waypoint graph serves every checkpoint (it depends on
    the run's dataset and the distance, not on the checkpoint).
    """
    from torchrl_goalplan.recipes.checkpoint_mean import (
        mean_over_checkpoints,
        mean_over_checkpoints_table,
    )
    from torchrl_goalplan.recipes.run_folder import last_kept_steps

    steps = last_kept_steps(run_dir, k)
    per_step: list[tuple[int, list[dict[str, Any]]]] = []
    built = None
    stem = _stem(options, methods)
    for step in steps:
        recipe = load_run(run_dir, step, methods)
        if options is not None and built is None:
            built = _graph(recipe, options)
        rows = _evaluate(recipe, options, built)
        if not rows:
            print(f"recipe {recipe.name} has nothing to evaluate")
            return 0
        print(f"step {step}:\n{_write_results(recipe, rows, newest=False, stem=stem)}")
        per_step.append((step, rows))
    combined = mean_over_checkpoints(per_step)
    table = mean_over_checkpoints_table(combined)
    atomic_write_text(json.dumps(combined, indent=2) + "\n", run_dir / f"{stem}_last{k}.json")
    atomic_write_text(table + "\n", run_dir / f"{stem}_last{k}.md")
    print(f"mean over the last {k} kept checkpoints (steps {steps}):\n{table}")
    return 0


CONVERT_USAGE = "usage: torchrl-goalplan convert SRC DST [--task NAME] [--fps N] [--overwrite]"


def _convert(argv: list[str]) -> int:
    from torchrl_goalplan.data.ogbench import convert_dataset

    if "--help" in argv or "-h" in argv:
        print(CONVERT_USAGE)
        print("  SRC.npz -> DST folder: OGBench's file as a LeRobot v3.0 dataset (--task: its")
        print("  OGBench dataset name, default the file's name); SRC folder -> DST.npz: back.")
        return 0
    words, options = [], {"task": None, "fps": 10, "overwrite": False}
    it = iter(argv)
    for word in it:
        if word == "--overwrite":
            options["overwrite"] = True
        elif word in ("--task", "--fps"):
            value = next(it, None)
            if value is None or (word == "--fps" and not value.isdigit()):
                print(f"torchrl-goalplan convert: {word} needs a value", file=sys.stderr)
                return 2
            options[word[2:]] = int(value) if word == "--fps" else value
        elif word.startswith("-"):
            print(f"torchrl-goalplan convert: unknown option {word!r}", file=sys.stderr)
            return 2
        else:
            words.append(word)
    if len(words) != 2:
        print(CONVERT_USAGE, file=sys.stderr)
        return 2
    dst = convert_dataset(words[0], words[1], **options)
    print(f"converted {words[0]} -> {dst}")
    return 0


def aggregate(run_dirs: Sequence[str | Path]) -> str:
    """Pool ``results.json`` of several runs: per method, means and 95% intervals over runs.

    The success rate (mean over runs with its interval, and pooled over all episodes with the
    Wilson 95% interval of the pooled count) where the rows have one, the goal reached at any
    step pooled the same way where the rows count it (``torchrl-goalplan crossbreed``), and the
    mean return per run (its mean over runs, the interval, and each run's value).

    Args:
        run_dirs: run folders (one per seed).

    Returns:
        A markdown table.

    Raises:
        FileNotFoundError: if a run has no results.json.
    """
    per_method: dict[str, list[dict[str, Any]]] = {}
    for d in run_dirs:
        path = Path(d) / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: evaluate that run first")
        for row in json.loads(path.read_text()):
            per_method.setdefault(row["method"], []).append(row)
    with_reached = any("reached" in r for rows in per_method.values() for r in rows)

    def over_runs(values: list[float], scale: float, unit: str, digits: int) -> str:
        mean, lo, hi = mean_confidence_interval(values)
        interval = (
            "-" if len(values) == 1 else f"[{scale * lo:.{digits}f}, {scale * hi:.{digits}f}]"
        )
        return f"{scale * mean:.{digits}f}{unit} | {interval}"

    def pooled(rows: list[dict[str, Any]], key: str) -> str:
        hits, n = sum(r[key] for r in rows), sum(r["episodes"] for r in rows)
        lo, hi = wilson_interval(hits, n)
        return f"{100 * hits / max(n, 1):.1f}% ({hits}/{n}) [{100 * lo:.1f}, {100 * hi:.1f}]"

    reached_head = " pooled reached, any step [Wilson 95%] |" if with_reached else ""
    lines = [
        "| method | runs | mean success | 95% interval over runs | pooled success [Wilson 95%] |"
        f"{reached_head} mean return | 95% interval over runs | per-run returns |",
        "|---|---|---|---|---|" + ("---|" if with_reached else "") + "---|---|---|",
    ]
    for method, rows in per_method.items():
        if "success_rate" in rows[0]:
            success = over_runs([r["success_rate"] for r in rows], 100, "%", 1)
            pooled_success = pooled(rows, "successes")
        else:  # reward tasks: returns only
            success, pooled_success = "- | -", "-"
        reached = ""
        if with_reached:
            reached = (
                f" {pooled(rows, 'reached')} |" if all("reached" in r for r in rows) else " - |"
            )
        returns = [r["mean_return"] for r in rows if "mean_return" in r]
        ret = over_runs(returns, 1, "", 2) if returns else "- | -"
        per_run = ", ".join(f"{x:.2f}" for x in returns) or "-"
        head = f"| {method} | {len(rows)} | {success} | {pooled_success} |"
        lines.append(f"{head}{reached} {ret} | {per_run} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``torchrl-goalplan``.

    Args:
        argv: the words after the command (default: ``sys.argv[1:]``).

    Returns:
        The exit status.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    try:
        if command == "recipes":
            for name, cls in sorted(RECIPES.items()):
                presets = ", ".join(sorted(cls.config_cls.presets)) or "-"
                doc = (cls.__doc__ or "").strip().splitlines()[0]
                print(f"{name:12s} presets: {presets:20s} {doc}")
            return 0
        if command == "train":
            return _train(rest)
        if command == "eval":
            return _eval(rest)
        if command == "aggregate":
            if not rest:
                print("usage: torchrl-goalplan aggregate RUN_DIR ...", file=sys.stderr)
                return 2
            print(aggregate(rest))
            return 0
        if command == "collect":
            from torchrl_goalplan.data.collection.collect import main as collect_main

            return collect_main(rest)
        if command == "reward-data":
            from torchrl_goalplan.data.collection.reward_tasks import main as reward_data_main

            return reward_data_main(rest)
        if command == "convert":
            return _convert(rest)
        if command == "crossbreed":
            from torchrl_goalplan.recipes.crossbreed import run_command

            print(run_command(rest))
            return 0
    except Preempted as err:
        print(f"torchrl-goalplan {command}: {err}", file=sys.stderr)
        return err.exit_code
    except (CheckpointError, NonFiniteLossError) as err:
        print(f"torchrl-goalplan {command}: {err}", file=sys.stderr)
        return 1
    except (
        ConfigError,
        RunDirError,
        RunInUseError,
        FileNotFoundError,
        FileExistsError,
        KeyError,
        ValueError,
    ) as err:
        print(f"torchrl-goalplan {command}: {err}", file=sys.stderr)
        return 2
    print(f"unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
