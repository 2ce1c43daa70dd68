"""Equal-update calibration of our GCBC against OGBench's own JAX GCBC (issue #32).

Both sides train for the same number of updates (``--steps``) on the same data and are
evaluated by OGBench's protocol (the env's 5 evaluation tasks x ``--eval-episodes`` episodes,
an episode a success when the agent reaches the goal, 1000 steps at most), one run per seed:

* **ours**: ``torchrl-goalplan train gcbc --preset ogbench --task TASK --dataset-root
  DATASET --run-dir OUT/ours/seedS --seed S --steps N --num-goals 5E`` in a subprocess (the
  run's ``results.json`` holds the per-task successes); the LeRobot folder ``--dataset-root``;
* **theirs**: ``reference/ogbench_calibration.py`` with ``--jax-python`` (a Python with
  ``jax``, ``flax``, ``optax``, ``distrax``, ``ml_collections`` and ``ogbench``) on OGBench's
  ``impls/`` at ``--ogbench-impls``: OGBench's ``GCDataset`` + ``GCBCAgent`` with
  ``agents/gcbc.py``'s ``get_config()`` and ``utils.evaluation.evaluate``, on the same data
  written as an OGBench ``.npz`` (``export_ogbench_dataset``; ``OUT/TASK.npz`` unless
  ``--npz``), to ``OUT/theirs/seedS.json``.

Both sides of a seed run at once (``--parallel 2``, the default) or one after the other
(``--parallel 1``). A side whose result file exists is not run again (``--force`` reruns it),
so an interrupted calibration continues where it stopped and finished seeds are only read.
The table (``OUT/calibration.md``, also printed) has per seed and pooled over seeds: the
successes with Wilson 95% intervals per side, per-task successes, a two-sided two-proportion
z-test, whether the intervals overlap, and the wall times.

``python benchmarks/calibrate_gcbc.py --dataset-root DATA --out-dir OUT --seeds 0 1 2 --steps
5000 --jax-python JAXVENV/bin/python --ogbench-impls OGBENCH/impls``; ``--smoke`` trains and
evaluates our side only, tiny (2 updates of a 16 x 16 MLP on 2 collected episodes, 5 test
episodes), in seconds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from bench_training import cpu_model  # noqa: E402

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "reference" / "ogbench_calibration.py"
NUM_TASKS = 5  # OGBench's evaluation tasks per env


# ------------------------------------------------------------------------------ statistics
def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of ``successes / n`` (95% for ``z = 1.96``)."""
    from torchrl_goalplan.training import wilson_interval

    return wilson_interval(successes, n, z)


def two_proportion_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p-value of the pooled two-proportion z-test of ``k1 / n1`` against ``k2 / n2``.

    Examples:
        >>> two_proportion_p(10, 100, 10, 100)
        1.0
        >>> round(two_proportion_p(30, 100, 10, 100), 4)
        0.0004
    """
    p = (k1 + k2) / (n1 + n2)
    se = math.sqrt(p * (1 - p) * (1 / n1 + 1 / n2))
    if se == 0:
        return 1.0
    z = (k1 / n1 - k2 / n2) / se
    return math.erfc(abs(z) / math.sqrt(2))


def overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether two intervals overlap."""
    return a[0] <= b[1] and b[0] <= a[1]


def welch_t(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """Welch's ``t`` of ``mean(a) - mean(b)`` and its Welch-Satterthwaite degrees of freedom.

    Examples:
        >>> t, df = welch_t([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
        >>> t, df
        (0.0, 4.0)
    """
    na, nb = len(a), len(b)
    ma, mb = sum(a) / na, sum(b) / nb
    va = sum((x - ma) ** 2 for x in a) / (na - 1)
    vb = sum((x - mb) ** 2 for x in b) / (nb - 1)
    se2 = va / na + vb / nb
    if se2 == 0:
        return 0.0, float(na + nb - 2)
    df = se2**2 / ((va / na) ** 2 / (na - 1) + (vb / nb) ** 2 / (nb - 1))
    return (ma - mb) / math.sqrt(se2), df


def _relabelings(a: Sequence[float], b: Sequence[float]):
    """Every split of ``a + b`` into groups of ``len(a)`` and ``len(b)`` (exact tests)."""
    from itertools import combinations

    pool = list(a) + list(b)
    for chosen in combinations(range(len(pool)), len(a)):
        picked = set(chosen)
        yield [pool[i] for i in chosen], [pool[i] for i in range(len(pool)) if i not in picked]


def permutation_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Exact two-sided permutation p of ``|mean(a) - mean(b)|`` over all relabelings.

    Examples:
        >>> permutation_p([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])  # the most extreme of 20 splits, x2
        0.1
    """
    obs = abs(sum(a) / len(a) - sum(b) / len(b))
    n = hits = 0
    for x, y in _relabelings(a, b):
        n += 1
        hits += abs(sum(x) / len(x) - sum(y) / len(y)) >= obs - 1e-12
    return hits / n


def sign_flip_p(diffs: Sequence[float]) -> float:
    """Exact two-sided sign-flip p of ``|mean(diffs)|`` (a paired permutation test).

    Examples:
        >>> sign_flip_p([1.0, 2.0, 3.0])  # all positive: 2 of the 8 sign patterns as extreme
        0.25
    """
    obs = abs(sum(diffs)) / len(diffs)
    hits = 0
    for signs in itertools.product((1.0, -1.0), repeat=len(diffs)):
        flipped = sum(s * d for s, d in zip(signs, diffs, strict=True))
        hits += abs(flipped) / len(diffs) >= obs - 1e-12
    return hits / 2 ** len(diffs)


def rank_sum_p(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """Exact Wilcoxon rank-sum (Mann-Whitney) p: one-sided ``a > b`` and two-sided.

    Ties get mid-ranks; the null distribution is the exact one of the rank sum of ``a`` over
    all relabelings (for the few seeds of a calibration).

    Examples:
        >>> rank_sum_p([4.0, 5.0, 6.0], [1.0, 2.0, 3.0])
        (0.05, 0.1)
    """
    pool = sorted(list(a) + list(b))
    ranks: dict[float, float] = {}
    for v in set(pool):
        first = pool.index(v)
        ranks[v] = first + 1 + (pool.count(v) - 1) / 2
    expect = len(a) * (len(pool) + 1) / 2
    obs = sum(ranks[v] for v in a)
    sums = [sum(ranks[v] for v in x) for x, _ in _relabelings(a, b)]
    greater = sum(s >= obs - 1e-12 for s in sums) / len(sums)
    two = sum(abs(s - expect) >= abs(obs - expect) - 1e-12 for s in sums) / len(sums)
    return greater, two


def seed_tests(
    results: dict[int, dict[str, dict[str, Any] | None]],
    labels: tuple[str, str] = ("ours", "OGBench"),
) -> str | None:
    """The seed-level comparison (the independent units): Welch's t, exact permutation and
    rank-sum p over the per-seed success rates; ``None`` with fewer than 2 seeds a side."""
    rates = {
        side: [100 * r["successes"] / r["episodes"] for s in results.values()
               if (r := s.get(side)) is not None]
        for side in ("ours", "theirs")
    }  # fmt: skip
    a, b = rates["ours"], rates["theirs"]
    if len(a) < 2 or len(b) < 2:
        return None
    t, df = welch_t(a, b)
    greater, two = rank_sum_p(a, b)
    paired = [
        100 * (s["ours"]["successes"] / s["ours"]["episodes"]
               - s["theirs"]["successes"] / s["theirs"]["episodes"])
        for s in results.values() if s.get("ours") and s.get("theirs")
    ]  # fmt: skip
    higher = sum(d > 0 for d in paired)
    x, y = labels
    return (
        f"Seed level ({len(a)} seeds {x}, {len(b)} {y}): mean difference "
        f"{sum(a) / len(a) - sum(b) / len(b):+.1f} points, Welch's t = {t:.2f} (df {df:.1f}), "
        f"exact permutation p = {permutation_p(a, b):.3f} (two-sided), rank-sum p = "
        f"{greater:.3f} ({x} > {y}) / {two:.3f} (two-sided); {x} higher in {higher} of "
        f"{len(paired)} seeds (seed numbers are not shared streams, so this is no paired test)."
    )


# ------------------------------------------------------------------------------ the sides
def ours_dir(args: argparse.Namespace, rule: str | None = None) -> Path:
    """Our side's folder: ``OUT/ours`` (the default goal rule) or ``OUT/ours-ogbench-rule``."""
    rule = args.goal_rule if rule is None else rule
    return Path(args.out_dir) / ("ours" if rule == "future" else f"ours-{rule}-rule")


def ours_command(args: argparse.Namespace, seed: int, run_dir: Path) -> list[str]:
    """The CLI command of our side for ``seed``."""
    rule = [] if args.goal_rule == "future" else ["--goal-rule", args.goal_rule]
    return [
        sys.executable, "-m", "torchrl_goalplan.cli", "train", "gcbc", "--preset", "ogbench",
        "--task", args.task, "--dataset-root", str(args.dataset_root), "--run-dir", str(run_dir),
        "--seed", str(seed), "--steps", str(args.steps),
        "--num-goals", str(NUM_TASKS * args.eval_episodes), *rule,
    ]  # fmt: skip


def theirs_command(args: argparse.Namespace, seed: int, out: Path) -> list[str]:
    """The reference command of OGBench's side for ``seed``."""
    return [
        args.jax_python, str(REFERENCE), "--ogbench-impls", args.ogbench_impls,
        "--data", str(args.npz), "--env-name", args.task, "--seed", str(seed),
        "--steps", str(args.steps), "--eval-episodes", str(args.eval_episodes), "--out", str(out),
    ]  # fmt: skip


def read_ours(run_dir: Path) -> dict[str, Any] | None:
    """Our side's result (successes, per task, times) from its run folder, or ``None``.

    The wall time is the driver's (``wall.json``) or, for a run started by hand with the same
    command, the time from its ``config.yaml`` (written at the start) to its ``results.json``.
    """
    path = run_dir / "results.json"
    if not path.is_file():
        return None
    row = json.loads(path.read_text())[0]
    wall_file = run_dir / "wall.json"
    cpu = None
    if wall_file.is_file():
        timing = json.loads(wall_file.read_text())
        wall, cpu = timing["wall_s"], timing.get("cpu_s")
    else:
        wall = path.stat().st_mtime - (run_dir / "config.yaml").stat().st_mtime
    return {
        "successes": row["successes"],
        "episodes": row["episodes"],
        "per_task": row.get("per_task", {}),
        "eval_s": row["eval_seconds"],
        "train_s": wall - row["eval_seconds"],
        "wall_s": wall,
        "cpu_s": cpu,
    }


def read_theirs(path: Path) -> dict[str, Any] | None:
    """OGBench's side's result from ``ogbench_calibration.py``'s JSON, or ``None``."""
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    return {
        "successes": d["successes"],
        "episodes": d["episodes"],
        "per_task": d["per_task"],
        "eval_s": d["eval_s"],
        "train_s": d["train_s"],
        "wall_s": d["train_s"] + d["eval_s"],
        "cpu_s": d.get("train_cpu_s", 0.0) + d.get("eval_cpu_s", 0.0),
    }


def export_npz(args: argparse.Namespace) -> None:
    """Write ``--dataset-root`` as the OGBench ``.npz`` the reference trains on (once)."""
    if Path(args.npz).is_file():
        return
    from torchrl_goalplan.data import export_ogbench_dataset, load_lerobot_dataset

    data = load_lerobot_dataset(args.dataset_root)
    export_ogbench_dataset(data, args.npz)
    print(f"exported {args.dataset_root} -> {args.npz} ({data.shape[0]} transitions)")


def run_seed(args: argparse.Namespace, seed: int) -> None:
    """Run the missing sides of ``seed`` (both at once with ``--parallel 2``)."""
    out = Path(args.out_dir)
    jobs: list[tuple[str, list[str], Path, Path, Path | None]] = []
    run_dir = ours_dir(args) / f"seed{seed}"
    if "ours" in args.sides and (args.force or read_ours(run_dir) is None):
        jobs.append(("ours", ours_command(args, seed, run_dir), run_dir.parent / f"seed{seed}.log",
                     run_dir, run_dir / "wall.json"))  # fmt: skip
    theirs = out / "theirs" / f"seed{seed}.json"
    if "theirs" in args.sides and (args.force or read_theirs(theirs) is None):
        jobs.append(("theirs", theirs_command(args, seed, theirs),
                     out / "theirs" / f"seed{seed}.log", theirs, None))  # fmt: skip
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.update(OMP_NUM_THREADS="1", JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    env["PYTHONPATH"] = os.pathsep.join(
        [str(HERE.parent), *filter(None, [os.environ.get("PYTHONPATH")])]
    )
    pending = list(jobs)
    running: list[tuple[str, subprocess.Popen, float, Path | None, Any]] = []
    while pending or running:
        while pending and len(running) < args.parallel:
            side, cmd, log, _, wall_file = pending.pop(0)
            log.parent.mkdir(parents=True, exist_ok=True)
            print(f"seed {seed}, {side}: {' '.join(cmd)}", flush=True)
            fh = open(log, "w")  # noqa: SIM115 (closed when the job ends)
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
            running.append((side, proc, time.perf_counter(), wall_file, fh))
        time.sleep(0.2)
        for job in list(running):
            side, proc, t0, wall_file, fh = job
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)  # its own CPU time too
            if pid == 0:
                continue
            proc.returncode = os.waitstatus_to_exitcode(status)
            running.remove(job)
            fh.close()
            wall = time.perf_counter() - t0
            cpu = usage.ru_utime + usage.ru_stime
            if proc.returncode != 0:
                raise RuntimeError(f"seed {seed}, {side} failed (exit {proc.returncode}): see log")
            if wall_file is not None:
                wall_file.write_text(json.dumps({"wall_s": wall, "cpu_s": cpu}) + "\n")
            print(f"seed {seed}, {side}: done in {wall:.0f} s ({cpu:.0f} s CPU)", flush=True)


# ------------------------------------------------------------------------------ the table
def _cell(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{k}/{n} = {100 * k / n:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


def _tasks(r: dict[str, Any]) -> str:
    return " / ".join(str(r["per_task"].get(str(t), ["-"])[0]) for t in range(1, NUM_TASKS + 1))


def _times(r: dict[str, Any] | None) -> str:
    if r is None:
        return "-"
    cpu = "" if r.get("cpu_s") is None else f" (CPU {r['cpu_s']:.0f})"
    return f"{r['train_s']:.0f} + {r['eval_s']:.0f}{cpu}"


def _verdict(o: dict[str, Any] | None, t: dict[str, Any] | None) -> tuple[str, str]:
    if o is None or t is None:
        return "-", "-"
    p = two_proportion_p(o["successes"], o["episodes"], t["successes"], t["episodes"])
    ov = overlap(wilson(o["successes"], o["episodes"]), wilson(t["successes"], t["episodes"]))
    return f"{p:.3f}", ("yes" if ov else "**no**")


def table(
    results: dict[int, dict[str, dict[str, Any] | None]],
    labels: tuple[str, str] = ("ours", "OGBench"),
) -> str:
    """The markdown table of the seeds' results (``results[seed][side]``), pooled row last."""
    x, y = labels
    head = (
        f"| seed | {x}: successes, rate [Wilson 95%] | {y}: successes, rate [Wilson 95%] "
        f"| {x} per task (1-5) | {y} per task (1-5) | two-proportion p | intervals overlap "
        f"| {x} wall: train + eval (process CPU), s | {y} wall: train + eval (CPU), s |\n"
        "|---|---|---|---|---|---:|---|---:|---:|"
    )
    lines = [head]
    pooled: dict[str, dict[str, Any]] = {}
    for seed in sorted(results):
        o, t = results[seed].get("ours"), results[seed].get("theirs")
        p, ov = _verdict(o, t)
        cells = [str(seed)]
        cells += [_cell(r["successes"], r["episodes"]) if r else "not run" for r in (o, t)]
        cells += [_tasks(r) if r else "-" for r in (o, t)]
        cells += [p, ov]
        cells += [_times(r) for r in (o, t)]
        lines.append("| " + " | ".join(cells) + " |")
        for side, r in (("ours", o), ("theirs", t)):
            if r is None:
                continue
            acc = pooled.setdefault(side, {"successes": 0, "episodes": 0, "per_task": {},
                                           "train_s": 0.0, "eval_s": 0.0, "seeds": 0})  # fmt: skip
            acc["successes"] += r["successes"]
            acc["episodes"] += r["episodes"]
            acc["train_s"] += r["train_s"]
            acc["eval_s"] += r["eval_s"]
            acc["seeds"] += 1
            for task, (k, _) in r["per_task"].items():
                acc["per_task"].setdefault(task, [0, 0])[0] += k
    if len(results) > 1 and pooled:
        o, t = pooled.get("ours"), pooled.get("theirs")
        p, ov = _verdict(o, t)
        cells = ["pooled"]
        cells += [_cell(r["successes"], r["episodes"]) if r else "not run" for r in (o, t)]
        cells += [_tasks(r) if r else "-" for r in (o, t)]
        cells += [p, ov]
        cells += [f"{r['train_s']:.0f} + {r['eval_s']:.0f} ({r['seeds']} runs)" if r else "-"
                  for r in (o, t)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
        cells = ["mean ± std over seeds"]
        for side in ("ours", "theirs"):
            rates = [100 * r["successes"] / r["episodes"] for s in results.values()
                     if (r := s.get(side)) is not None]  # fmt: skip
            cells.append(_mean_std(rates))
        lines.append("| " + " | ".join(cells) + " | | | | | | |")
    return "\n".join(lines)


def _mean_std(rates: list[float]) -> str:
    """``mean ± sample std (n seeds)`` of success rates in %."""
    if not rates:
        return "-"
    mean = sum(rates) / len(rates)
    if len(rates) == 1:
        return f"{mean:.1f}% (1 seed)"
    std = math.sqrt(sum((r - mean) ** 2 for r in rates) / (len(rates) - 1))
    return f"{mean:.1f} ± {std:.1f}% ({len(rates)} seeds)"


# ------------------------------------------------------------------------------ main
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", default=None, help="the LeRobot dataset (ours)")
    p.add_argument("--npz", default=None, help="the same data as an OGBench .npz (theirs)")
    p.add_argument("--task", default="pointmaze-medium-navigate-v0")
    p.add_argument("--out-dir", default="calibration")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=5000, help="updates, both sides")
    p.add_argument("--eval-episodes", type=int, default=50, help="per task, both sides")
    p.add_argument("--sides", nargs="+", default=["ours", "theirs"], choices=("ours", "theirs"))
    p.add_argument("--parallel", type=int, default=2, choices=(1, 2))
    p.add_argument("--force", action="store_true", help="rerun sides whose results exist")
    p.add_argument("--report-only", action="store_true", help="only read results, run nothing")
    p.add_argument("--ogbench-impls", default=None, help="OGBench's impls/ folder")
    p.add_argument("--jax-python", default=None, help="Python of a venv with jax, ogbench, ...")
    p.add_argument("--smoke", action="store_true", help="ours only, tiny, in seconds")
    p.add_argument(
        "--goal-rule",
        choices=("future", "ogbench"),
        default="future",
        help="our side's hindsight goal rule (train gcbc --goal-rule); 'ogbench' runs go to "
        "OUT/ours-ogbench-rule",
    )
    p.add_argument(
        "--compare-rules",
        action="store_true",
        help="with --report-only: our two goal rules side by side (OUT/ours vs "
        "OUT/ours-ogbench-rule), written to OUT/rules.md",
    )
    args = p.parse_args(argv)
    if args.npz is None:
        args.npz = str(Path(args.out_dir) / f"{args.task}.npz")
    return args


def smoke() -> int:
    """Our side in this process, tiny: collect 2 episodes, 2 updates, 5 test episodes."""
    from torchrl_goalplan.cli import main as cli

    tmp = Path(tempfile.mkdtemp(prefix="calibrate_gcbc_"))
    run_dir = tmp / "ours" / "seed0"
    t0 = time.perf_counter()
    status = cli(
        [
            "train", "gcbc", "--preset", "ogbench", "--dataset-root", str(tmp / "data"),
            "--run-dir", str(run_dir), "--seed", "0", "--steps", "2", "--cells", "16", "16",
            "--batch-size", "32", "--num-episodes", "2", "--episode-steps", "20",
            "--num-goals", "5", "--eval-envs", "5", "--log-every", "1", "--checkpoint-every", "2",
        ]
    )  # fmt: skip
    if status != 0:
        return status
    (run_dir / "wall.json").write_text(json.dumps({"wall_s": time.perf_counter() - t0}))
    print(f"CPU: {cpu_model()}; smoke: ours only (theirs not run)")
    print(table({0: {"ours": read_ours(run_dir), "theirs": None}}))
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


def compare_rules(args: argparse.Namespace) -> int:
    """Our runs with the two goal rules, seed by seed (read only), to ``OUT/rules.md``."""
    results = {
        seed: {
            "ours": read_ours(ours_dir(args, "future") / f"seed{seed}"),
            "theirs": read_ours(ours_dir(args, "ogbench") / f"seed{seed}"),
        }
        for seed in args.seeds
    }
    labels = ("FutureUniformGoals", "OGBench's rule")
    text = table(results, labels)
    tests = seed_tests(results, labels)
    if tests:
        text += "\n\n" + tests
    diffs = [
        100 * (r["ours"]["successes"] / r["ours"]["episodes"]
               - r["theirs"]["successes"] / r["theirs"]["episodes"])
        for r in results.values() if r["ours"] and r["theirs"]
    ]  # fmt: skip
    if len(diffs) >= 2:
        text += (
            f"\n\nPaired by seed ({len(diffs)} seeds; a seed draws the same initial weights, "
            "rows and uniforms under both rules, which map the uniforms to different goals): "
            f"mean difference "
            f"{sum(diffs) / len(diffs):+.1f} points, exact sign-flip p = {sign_flip_p(diffs):.3f} "
            "(two-sided)."
        )
    (Path(args.out_dir) / "rules.md").write_text(
        f"CPU: {cpu_model()}; {args.task}, {args.steps} updates, ours with either goal rule\n\n"
        f"{text}\n"
    )
    print(text, flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the calibration (or read it) and print and write the table; the exit status."""
    args = parse_args(argv)
    if args.smoke:
        return smoke()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        if "theirs" in args.sides and not (args.jax_python and args.ogbench_impls):
            print("theirs needs --jax-python and --ogbench-impls", file=sys.stderr)
            return 2
        if args.dataset_root is None:
            print("--dataset-root is needed", file=sys.stderr)
            return 2
        if "theirs" in args.sides:
            export_npz(args)
    if args.compare_rules:
        return compare_rules(args)
    results: dict[int, dict[str, dict[str, Any] | None]] = {}
    for seed in args.seeds:
        if not args.report_only:
            run_seed(args, seed)
        results[seed] = {
            "ours": read_ours(ours_dir(args) / f"seed{seed}"),
            "theirs": read_theirs(out / "theirs" / f"seed{seed}.json"),
        }
        text = table(results)
        tests = seed_tests(results)
        if tests:
            text += "\n\n" + tests
        (out / "calibration.md").write_text(
            f"CPU: {cpu_model()}; {args.task}, {args.steps} updates per side, "
            f"{NUM_TASKS} tasks x {args.eval_episodes} episodes per run\n\n{text}\n"
        )
        print(text, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
