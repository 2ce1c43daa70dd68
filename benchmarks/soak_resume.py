"""Soak run: train a recipe while killing it at random moments, and compare with an unkilled run.

The same ``torchrl-goalplan train`` command runs twice on one dataset: once uninterrupted (the
reference), once killed ``--interruptions`` times, each time with SIGKILL or SIGTERM (drawn at
random) at a random moment, and started again after each kill until it finishes. Then the two
runs' final checkpoints (every parameter and optimiser state) and logs (every scalar row but
the timings) are compared: the promise of docs/reliability.md is that they are identical.

A moment is drawn as the reference run's start-up time (imports, building, loading the
dataset) plus a uniform share of its training time, so that most kills land in the middle of
training; some land during start-up or inside a checkpoint write.

Run::

    python benchmarks/soak_resume.py                       # GCBC, 20k updates, 20 kills
    python benchmarks/soak_resume.py --smoke               # tiny: 3 kills, under a minute or two

It prints one line per kill and a final table, and writes ``soak.json`` / ``soak.md`` into
``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_training import cpu_model  # noqa: E402

from torchrl_goalplan.training import checkpoints, load_checkpoint  # noqa: E402

SIGNALS = {"SIGKILL": signal.SIGKILL, "SIGTERM": signal.SIGTERM}


def train_command(run_dir: Path, dataset: Path, args: argparse.Namespace) -> list[str]:
    """The ``torchrl-goalplan train gcbc`` command of one run."""
    return [
        sys.executable, "-m", "torchrl_goalplan.cli", "train", "gcbc", "--preset", "quick",
        "--run-dir", str(run_dir), "--dataset-root", str(dataset),
        "--steps", str(args.steps), "--log-every", str(args.log_every),
        "--checkpoint-every", str(args.checkpoint_every),
        "--num-episodes", str(args.episodes), "--num-goals", str(args.goals),
        "--cells", *map(str, args.cells), "--batch-size", str(args.batch_size),
    ]  # fmt: skip


def _first_log_row(run_dir: Path, proc: subprocess.Popen, t0: float) -> float:
    """Seconds from the start until the run logged its first row (its start-up time)."""
    csv = run_dir / "logs" / "scalars" / "loss_actor.csv"
    while proc.poll() is None:
        if csv.is_file() and csv.stat().st_size > 0:
            return time.perf_counter() - t0
        time.sleep(0.02)
    return time.perf_counter() - t0


def reference_run(cmd: list[str], run_dir: Path) -> dict[str, float]:
    """Runs ``cmd`` once to the end; returns its start-up and total times."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    startup = _first_log_row(run_dir, proc, t0)
    _, err = proc.communicate()
    if proc.returncode:
        raise SystemExit(f"the reference run failed:\n{err[-3000:]}")
    return {"startup_s": startup, "total_s": time.perf_counter() - t0}


def interrupted_run(
    cmd: list[str], run_dir: Path, times: dict[str, float], n: int, rng: random.Random
) -> tuple[list[dict[str, Any]], int]:
    """Runs ``cmd`` to the end, killing it ``n`` times; returns the kills and the starts."""
    kills: list[dict[str, Any]] = []
    starts = 0
    order = sorted(SIGNALS) * (n // 2 + 1)  # as many of each signal, in a random order
    rng.shuffle(order)
    train_s = max(times["total_s"] - times["startup_s"], 1.0)
    while True:
        starts += 1
        resumed = checkpoints(run_dir / "checkpoints")
        step0 = int(resumed[-1].stem.split("_")[1]) if resumed else 0
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if len(kills) >= n:
            _, err = proc.communicate()
            if proc.returncode:
                raise SystemExit(f"the final resume failed:\n{err[-3000:]}")
            return kills, starts
        name = order[len(kills)]
        delay = times["startup_s"] * rng.uniform(0.5, 1.0) + rng.uniform(0, 1.0) * train_s / n
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(SIGNALS[name])
        _, err = proc.communicate()
        if proc.returncode == 0:  # it finished before the kill: start it once more
            return kills, starts
        expected = {-signal.SIGKILL: "SIGKILL", 128 + signal.SIGTERM: "SIGTERM"}
        expected[-signal.SIGTERM] = "SIGTERM"  # before the loop: the default handler
        if expected.get(proc.returncode) != name:
            raise SystemExit(f"start {starts} ended with status {proc.returncode}:\n{err[-3000:]}")
        kept = checkpoints(run_dir / "checkpoints")
        step1 = int(kept[-1].stem.split("_")[1]) if kept else 0
        kills.append(
            {
                "signal": name,
                "after_s": round(time.perf_counter() - t0, 2),
                "status": proc.returncode,
                "resumed_from": step0,
                "checkpoint_after": step1,
            }
        )
        print(  # noqa: T201 (benchmark output)
            f"kill {len(kills):2d}/{n}: {name} after {kills[-1]['after_s']:6.2f} s, "
            f"status {proc.returncode}, checkpoint {step0} -> {step1}",
            flush=True,
        )


def compare(ref: Path, run: Path) -> dict[str, Any]:
    """The largest difference between the two runs' final checkpoints, and their logs."""
    a = load_checkpoint(checkpoints(ref / "checkpoints")[-1])
    b = load_checkpoint(checkpoints(run / "checkpoints")[-1])
    diffs, count = [], 0

    def walk(x: Any, y: Any, where: str) -> None:
        nonlocal count
        if isinstance(x, torch.Tensor):
            count += 1
            equal = x.shape == y.shape and torch.equal(x, y)
            diffs.append(0.0 if equal else float((x.double() - y.double()).abs().max()))
        elif isinstance(x, dict):
            if set(x) != set(y):
                raise SystemExit(f"{where}: the checkpoints hold other keys")
            for k in x:
                walk(x[k], y[k], f"{where}/{k}")
        elif isinstance(x, list | tuple):
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                walk(u, v, f"{where}/{i}")
        elif x != y:
            diffs.append(float("inf"))

    walk(a["recipe"], b["recipe"], "recipe")

    def rows(folder: Path) -> dict[str, list[str]]:
        return {
            p.name: p.read_text().splitlines()
            for p in sorted((folder / "logs" / "scalars").glob("*.csv"))
            if p.name != "updates_per_second.csv"
        }

    ra, rb = rows(ref), rows(run)
    return {
        "step": (a["step"], b["step"]),
        "tensors": count,
        "max_abs_difference": max(diffs) if diffs else 0.0,
        "log_files": len(ra),
        "log_rows": sum(len(v) for v in ra.values()),
        "logs_identical": ra == rb,
    }


def main(argv: list[str] | None = None) -> int:
    """Runs the soak; returns 0 when the runs are identical."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="outputs/soak")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--interruptions", type=int, default=20)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--goals", type=int, default=5)
    p.add_argument("--cells", type=int, nargs="+", default=[256, 256])
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--seed", type=int, default=0, help="seed of the kill moments and signals")
    p.add_argument("--smoke", action="store_true", help="tiny sizes and 3 kills")
    args = p.parse_args(argv)
    if args.smoke:
        args.steps, args.interruptions, args.log_every, args.checkpoint_every = 400, 3, 10, 50
        args.episodes, args.goals, args.cells, args.batch_size = 10, 2, [32, 32], 64
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"{out} is not empty: choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    dataset = out / "dataset"
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    ref_cmd = train_command(out / "reference", dataset, args)
    run_cmd = train_command(out / "interrupted", dataset, args)
    t0 = time.perf_counter()
    prep = train_command(out / "prep", dataset, args)  # collects the shared dataset, 0 updates
    prep[prep.index("--steps") + 1] = "0"
    subprocess.run(prep, check=True, stdout=subprocess.DEVNULL)
    times = reference_run(ref_cmd, out / "reference")
    print(  # noqa: T201
        f"reference: start-up {times['startup_s']:.1f} s, total {times['total_s']:.1f} s",
        flush=True,
    )
    kills, starts = interrupted_run(
        run_cmd, out / "interrupted", times, args.interruptions, random.Random(args.seed)
    )
    result = {
        "cpu": cpu_model(),
        "command": " ".join(run_cmd),
        "steps": args.steps,
        "interruptions": len(kills),
        "sigkill": sum(k["signal"] == "SIGKILL" for k in kills),
        "sigterm": sum(k["signal"] == "SIGTERM" for k in kills),
        "starts": starts,
        "reference_s": round(times["total_s"], 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "kills": kills,
        **compare(out / "reference", out / "interrupted"),
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    table = "\n".join(
        [
            "| steps | kills (SIGKILL / SIGTERM) | starts | tensors compared | max abs difference "
            "| log rows | logs identical | CPU |",
            "|---|---|---|---|---|---|---|---|",
            f"| {args.steps} | {len(kills)} ({result['sigkill']} / {result['sigterm']}) | "
            f"{starts} | {result['tensors']} | {result['max_abs_difference']:g} | "
            f"{result['log_rows']} | {result['logs_identical']} | {result['cpu']} |",
        ]
    )
    (out / "soak.md").write_text(table + "\n")
    print(table)  # noqa: T201
    identical = result["max_abs_difference"] == 0.0 and result["logs_identical"]
    return 0 if identical and result["step"][0] == result["step"][1] == args.steps else 1


if __name__ == "__main__":
    raise SystemExit(main())
