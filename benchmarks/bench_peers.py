"""Our updates next to OGBench's own JAX agents on the same core, data, sizes and batch.

Rows (issue #32, "Against the reference implementations on the same CPU"):

* ``gcbc``: ``torchrl-goalplan train gcbc --preset ogbench``'s update (``GCBCRecipe.update``:
  relabelled batch, loss, backward, Adam) against OGBench's training loop with
  ``agents/gcbc.py`` (``GCDataset.sample`` + ``GCBCAgent.update``);
* ``distance``: MBOLD's CQL-TD3 distance (``GCDistanceLoss`` through the MBOLD recipe's fused
  update, its relabelling buffer included) against ``agents/gciql.py``, both at
  ``--hidden`` for every network;
* ``value``: a goal value with an advantage-weighted actor (``GoalValueLoss`` + ``WGCSLLoss``
  with the advantage weight, GOPlan's goal value: the nearest of ours to GCIVL) against
  ``agents/gcivl.py``;
* ``sampling``: ``GoalRelabelReplayBuffer`` (uniform future goals) ``.sample()`` against
  ``GCDataset.sample`` at the same batch;
* ``sampling_plain``: TorchRL's own ``TensorDictReplayBuffer`` on a ``LazyTensorStorage`` of the
  same stored keys, ``.sample()`` with no relabelling at all, against the same
  ``GCDataset.sample``: what any relabeller built on TorchRL's buffer starts from;
* ``matmul bound``: the bare forward + backward matmuls of one update of the ``--hidden`` MLP
  at the batch (torch on our side, jitted JAX on theirs): what the core's matmuls allow.

The data are maze-like episodes synthesised here (2-d positions, 2-d actions in [-1, 1],
``--episodes`` x ``--steps``), saved as an OGBench compact ``.npz`` that both sides load. Both
sides are pinned to ``--core`` with one thread (one torch thread; single-threaded XLA) and
timed interleaved (ours, theirs, ours, ...), best of ``--repeats``. Each cell gives updates/s by
process CPU time (robust to other jobs on the core) and by wall time. The reference side runs
with ``--jax-python`` in a subprocess (``reference/ogbench_peer.py``) on OGBench's ``impls/`` at
``--ogbench-impls``; without both, its rows are skipped with a message.

``python benchmarks/bench_peers.py --ogbench-impls PATH/impls --jax-python PATH/bin/python``;
``--smoke`` is a tiny run of our side in seconds (the test).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_training import cpu_model  # noqa: E402

ROWS = ("gcbc", "gcbc_before", "distance", "value", "sampling", "sampling_plain", "bound")
SAMPLING = ("sampling", "sampling_plain")
THEIR_AGENT = {"gcbc": "gcbc", "gcbc_before": "gcbc", "distance": "gciql", "value": "gcivl"}


def load_average() -> str:
    """The 1, 5 and 15 minute load averages."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def synthesize(path: Path, episodes: int, steps: int, seed: int = 0) -> None:
    """Maze-like episodes in OGBench's compact layout (``observations``, ``actions``,
    ``terminals``, ``valids``): a point in a 20 x 20 box driven by noisy, clipped,
    piecewise-constant headings."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-1, 1, (episodes, steps // 50 + 1, 2)).repeat(50, 1)[:, :steps]
    actions = np.clip(heading + rng.normal(0, 0.5, (episodes, steps, 2)), -1, 1)
    start = rng.uniform(2, 18, (episodes, 1, 2))
    obs = np.clip(start + np.cumsum(0.2 * actions, 1), 0, 20).astype(np.float32)
    terminals = np.zeros((episodes, steps), np.float32)
    terminals[:, -1] = 1
    np.savez(
        path,
        observations=obs.reshape(-1, 2),
        actions=actions.astype(np.float32).reshape(-1, 2),
        terminals=terminals.reshape(-1),
        valids=1 - terminals.reshape(-1),
    )


# ------------------------------------------------------------------------------------ ours
def ours_gcbc(
    data: Path, hidden: Sequence[int], batch: int, run_dir: Path, aten_gelu: bool = False
) -> tuple:
    """``GCBCRecipe`` at the ogbench preset: its ``update``, its buffer's ``sample``, and the
    ``sample`` of a plain TorchRL buffer holding the same stored keys (no relabelling).

    ``aten_gelu``: the actor's activations swapped for ATen's ``nn.GELU(approximate="tanh")``
    (the recipe before the sigmoid-form ``TanhGELU``: the "before" row).
    """
    from torchrl_goalplan.recipes.gcbc import GCBCConfig, GCBCRecipe

    cfg = GCBCConfig.from_sources(
        preset="ogbench",
        overrides=dict(
            dataset_root=str(data),
            run_dir=str(run_dir),
            cells=tuple(hidden),
            batch_size=batch,
            num_threads=1,
        ),
    )
    recipe = GCBCRecipe(cfg)
    recipe.build()
    if aten_gelu:
        mlp = recipe.actor.module.mlp
        for i, layer in enumerate(mlp):
            if isinstance(layer, torch.nn.GELU):
                mlp[i] = torch.nn.GELU(approximate="tanh")
    step = [0]

    def run(n: int) -> None:
        for _ in range(n):
            recipe.update(step[0])
            step[0] += 1

    def sample(n: int) -> None:
        for _ in range(n):
            recipe.buffer.sample()

    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    stored = recipe.buffer[:]
    plain_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(stored)), batch_size=batch)
    plain_rb.extend(stored)

    def plain(n: int) -> None:
        for _ in range(n):
            plain_rb.sample()

    return run, sample, plain


def ours_distance(data: Path, hidden: Sequence[int], batch: int, run_dir: Path) -> Callable:
    """The MBOLD recipe's distance update (``GCDistanceLoss``, fused path) with its sampling."""
    from torchrl_goalplan.recipes.mbold import MBOLDConfig, MBOLDRecipe

    cfg = MBOLDConfig.from_sources(
        preset="ogbench",
        overrides=dict(
            dataset_root=str(data),
            run_dir=str(run_dir),
            distance_cells=tuple(hidden),
            distance_batch_size=batch,
            num_threads=1,
        ),
    )
    from torchrl_goalplan.data import load_ogbench_dataset

    td = load_ogbench_dataset(data, task=cfg.task)
    goal = td.get("achieved_goal")  # overwritten by the relabelling; the fused step reads both
    td.set("desired_goal", goal.clone())
    td.set(("next", "desired_goal"), goal.clone())
    recipe = MBOLDRecipe(cfg)
    recipe.setup(td)
    step = [0]

    def run(n: int) -> None:
        for _ in range(n):
            recipe.fused_distance(recipe.distance_rb.sample(), step[0])
            step[0] += 1

    return run


def ours_value(data: Path, hidden: Sequence[int], batch: int) -> Callable:
    """GOPlan's goal value (``GoalValueLoss``, target network) and an advantage-weighted actor
    (``WGCSLLoss`` with the exponential advantage weight), GELU MLPs, fused Adam."""
    from tensordict.nn import TensorDictModule
    from torchrl.data import LazyTensorStorage
    from torchrl.objectives import SoftUpdate

    from torchrl_goalplan.data import (
        FutureUniformGoals,
        GoalRelabelReplayBuffer,
        load_ogbench_dataset,
    )
    from torchrl_goalplan.modules.gc_actor import GCActor
    from torchrl_goalplan.modules.goal_value import GoalValue
    from torchrl_goalplan.objectives import GCSLLoss, GoalValueLoss
    from torchrl_goalplan.recipes.common import adam
    from torchrl_goalplan.recipes.gcbc import TanhGELU

    td = load_ogbench_dataset(data, task="pointmaze-medium-navigate-v0")
    obs_dim, goal_dim = td["observation"].shape[-1], td["achieved_goal"].shape[-1]
    act_dim = td["action"].shape[-1]
    value: TensorDictModule = GoalValue(
        obs_dim, goal_dim, num_cells=tuple(hidden), activation_class=TanhGELU
    )
    actor = GCActor(
        obs_dim, goal_dim, act_dim, num_cells=tuple(hidden), activation_class=TanhGELU,
        squash=False, init="xavier", final_init_scale=0.01,
    )  # fmt: skip
    vloss = GoalValueLoss(value, gamma=0.99)  # shares the value's parameters with aloss
    aloss = GCSLLoss(actor, value, advantage_weighting=True, gamma=0.99)
    updater = SoftUpdate(vloss, tau=0.005)
    vopt = adam(vloss.value_network_params.values(True, True), 3e-4)
    aopt = adam(aloss.actor_network_params.values(True, True), 3e-4)
    buffer = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0}, storage=LazyTensorStorage(td.shape[0]), batch_size=batch
    )
    buffer.extend(td)

    def run(n: int) -> None:
        for _ in range(n):
            b = buffer.sample()
            lv = vloss(b)["loss_value"]
            vopt.zero_grad(set_to_none=True)
            lv.backward()
            vopt.step()
            updater.step()
            la = aloss(b)["loss_actor"]
            aopt.zero_grad(set_to_none=True)
            la.backward()
            aopt.step()

    return run


def ours_bound(hidden: Sequence[int], batch: int, obs_dim: int = 2, act_dim: int = 2) -> Callable:
    """The bare forward + backward matmuls of one update of the actor MLP, torch."""
    dims = [2 * obs_dim, *hidden, act_dim]
    ws = [torch.randn(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]
    xs = [torch.randn(batch, d) for d in dims[:-1]]
    gs = [torch.randn(batch, d) for d in dims[1:]]

    def run(n: int) -> None:
        for _ in range(n):
            for x, w in zip(xs, ws, strict=True):
                torch.mm(x, w.t())  # forward, as nn.Linear
            for x, g in zip(xs, gs, strict=True):
                torch.mm(g.t(), x)  # dW
            for g, w in zip(gs[1:], ws[1:], strict=True):
                torch.mm(g, w)  # dX (none for the first layer's input)

    return run


# ------------------------------------------------------------------------------------ theirs
class Reference:
    """OGBench's agents in a JAX subprocess (``reference/ogbench_peer.py``), timed on request."""

    def __init__(self, python: str, impls: str, data: Path, agents: list[str], args) -> None:
        env = dict(os.environ)
        env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        env.update(OMP_NUM_THREADS="1", JAX_PLATFORMS="cpu")
        cmd = [
            python, str(Path(__file__).parent / "reference" / "ogbench_peer.py"), "--impls", impls,
            "--data", str(data), "--agents", *agents, "--hidden", *map(str, args.hidden),
            "--batch", str(args.batch), "--core", str(args.core),
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        self.ready = self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the reference process ended (exit {self.proc.wait()})")
        return json.loads(line)

    def time(self, command: str) -> tuple[float, float]:
        """``(wall, cpu)`` seconds of ``command`` in the subprocess."""
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        out = self._read()
        if "error" in out:
            raise RuntimeError(out["error"])
        return out["seconds"], out["cpu_seconds"]

    def close(self) -> None:
        """Ends the subprocess."""
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=60)


def time_ours(fn: Callable[[int], None], n: int) -> tuple[float, float]:
    """``(wall, cpu)`` seconds of ``fn(n)``."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn(n)
    return time.perf_counter() - t0, time.process_time() - c0


# ------------------------------------------------------------------------------------ main
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ogbench-impls", default=None, help="OGBench's impls/ folder")
    p.add_argument("--jax-python", default=None, help="Python of a venv with jax, flax, ...")
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=1001, help="steps per episode")
    p.add_argument("--hidden", type=int, nargs="+", default=[512, 512, 512])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--updates", type=int, default=10, help="updates per timed repeat")
    p.add_argument("--samples", type=int, default=100, help="sample calls per timed repeat")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--core", type=int, default=None, help="CPU to pin to (default: the last)")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--smoke", action="store_true", help="tiny: 2 episodes, 16 x 16, batch 32")
    args = p.parse_args(argv)
    if args.smoke:
        args.episodes, args.steps, args.hidden, args.batch = 4, 51, [16, 16], 32
        args.updates, args.samples, args.repeats = 2, 3, 2
    if args.core is None:
        args.core = max(os.sched_getaffinity(0))
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print the table; returns the exit status."""
    args = parse_args(argv)
    os.sched_setaffinity(0, {args.core})
    torch.set_num_threads(1)
    torch.manual_seed(0)
    with_ref = bool(args.ogbench_impls and args.jax_python)
    if not with_ref:
        print(
            "reference rows skipped: pass --ogbench-impls (OGBench's impls/ folder) and "
            "--jax-python (a Python with jax, flax, distrax, optax, ml_collections)"
        )
    tmp = Path(tempfile.mkdtemp(prefix="bench_peers_"))
    data = tmp / "data.npz"
    synthesize(data, args.episodes, args.steps)
    print(
        f"CPU: {cpu_model()}; pinned to core {args.core}, 1 thread; torch {torch.__version__}; "
        f"load average {load_average()} (start)"
    )
    print(
        f"data: {args.episodes} x {args.steps} steps (2-d obs, 2-d actions), MLPs "
        f"{'x'.join(map(str, args.hidden))}, batch {args.batch}; best of {args.repeats} x "
        f"{args.updates} updates ({args.samples} samples), interleaved"
    )
    ours: dict[str, Callable[[int], None]] = {}
    build_s: dict[str, float] = {}
    for row in args.rows:
        t0 = time.perf_counter()
        if row in ("gcbc", *SAMPLING) and "gcbc" not in ours:
            run, sample, plain = ours_gcbc(data, args.hidden, args.batch, tmp / "gcbc")
            ours["gcbc"], ours["sampling"], ours["sampling_plain"] = run, sample, plain
        if row == "gcbc_before":
            ours[row] = ours_gcbc(data, args.hidden, args.batch, tmp / "gcbc0", aten_gelu=True)[0]
        elif row == "distance":
            ours["distance"] = ours_distance(data, args.hidden, args.batch, tmp / "mbold")
        elif row == "value":
            ours["value"] = ours_value(data, args.hidden, args.batch)
        elif row == "bound":
            ours["bound"] = ours_bound(args.hidden, args.batch)
        build_s[row] = time.perf_counter() - t0
    ref = None
    if with_ref:
        agents = list(dict.fromkeys(THEIR_AGENT[r] for r in args.rows if r in THEIR_AGENT))
        ref = Reference(args.jax_python, args.ogbench_impls, data, agents, args)
        print(f"reference: jax {ref.ready['jax']}, compile (s): {ref.ready['compile_s']}")

    def our_call(row: str) -> Callable[[], tuple[float, float]]:
        return lambda: time_ours(ours[row], args.samples if row in SAMPLING else args.updates)

    def their_call(row: str) -> Callable[[], tuple[float, float]]:
        if row in SAMPLING:
            return lambda: ref.time(f"sample {args.samples}")
        if row == "bound":
            return lambda: ref.time(f"bound {args.updates}")
        return lambda: ref.time(f"run {THEIR_AGENT[row]} {args.updates}")

    calls = {row: [("ours", our_call(row))] for row in args.rows}
    if ref is not None:
        for row in args.rows:
            calls[row].append(("theirs", their_call(row)))
    for row in args.rows:  # warm-up
        for _, fn in calls[row]:
            fn()
    best: dict[tuple[str, str], list[float]] = {}
    try:
        for _ in range(args.repeats):
            for row in args.rows:
                for side, fn in calls[row]:
                    wall, cpu = fn()
                    cur = best.setdefault((row, side), [float("inf"), float("inf")])
                    cur[0], cur[1] = min(cur[0], cpu), min(cur[1], wall)
    finally:
        if ref is not None:
            ref.close()
    per = {r: args.samples if r in SAMPLING else args.updates for r in args.rows}
    unit = {r: "samples/s" if r in SAMPLING else "updates/s" for r in args.rows}
    names = {
        "gcbc": ("GCBC (`GCBCRecipe.update`)", "`gcbc.py` (sample + update)"),
        "gcbc_before": ("GCBC, before (ATen tanh-GELU)", "`gcbc.py` (sample + update)"),
        "distance": ("CQL-TD3 distance (`GCDistanceLoss`, fused)", "`gciql.py` (sample + update)"),
        "value": ("goal value + AW actor (`GoalValueLoss` + `WGCSLLoss`)", "`gcivl.py`"),
        "sampling": ("`GoalRelabelReplayBuffer.sample`", "`GCDataset.sample`"),
        "sampling_plain": (
            "TorchRL `TensorDictReplayBuffer.sample`, no relabelling",
            "`GCDataset.sample`",
        ),
        "bound": ("bare torch matmuls of the GCBC update", "bare jitted JAX matmuls"),
    }
    results = []
    print()
    print("| row | ours | by CPU time | by wall time | OGBench | by CPU time | by wall time "
          "| ours / theirs (CPU) |")  # fmt: skip
    print("|---|---|---:|---:|---|---:|---:|---:|")
    for row in args.rows:
        o = best[(row, "ours")]
        rate = [per[row] / o[0], per[row] / o[1]]
        if row in SAMPLING:
            rate = [x * args.batch for x in rate]
        t = best.get((row, "theirs"))
        trate = None
        if t is not None:
            trate = [per[row] / t[0], per[row] / t[1]]
            if row in SAMPLING:
                trate = [x * args.batch for x in trate]
        ratio = f"{rate[0] / trate[0]:.2f}x" if trate else "-"
        tr = f"{trate[0]:,.1f} | {trate[1]:,.1f}" if trate else "skipped | -"
        print(
            f"| {row} ({unit[row]}) | {names[row][0]} | {rate[0]:,.1f} | {rate[1]:,.1f} "
            f"| {names[row][1]} | {tr} | {ratio} |"
        )
        results.append(dict(row=row, ours=rate, theirs=trate, unit=unit[row]))
    print(f"\nbuild (s): {({k: round(v, 1) for k, v in build_s.items()})}; "
          f"load average {load_average()} (end)")  # fmt: skip
    if args.json:
        Path(args.json).write_text(
            json.dumps(dict(cpu=cpu_model(), args=vars(args), results=results), indent=1)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
