"""Our GCBC trained from OGBench's initial actor and/or on OGBench's own batches (issue #32).

The equal-update calibration (``benchmarks/calibrate_gcbc.py``, ``docs/benchmarks.md``) found our
GCBC 10-15 points above OGBench's JAX GCBC after 2,000 updates in each of 3 seeds. The two sides
differ there only by their random streams (initial weights, batch rows, goal draws) and by
OGBench's rounded goal rule; this script removes them one at a time. It builds our run exactly
as ``torchrl-goalplan train gcbc --preset ogbench`` does (``restore``: seeding, then
``GCBCRecipe.build``: the LeRobot data, the ``GCActor``, ``GCSLLoss``, fused Adam and the
``FutureUniformGoals`` buffer), then, from a trace of OGBench's training of the same seed
(``benchmarks/reference/ogbench_gcbc_trace.py``, run with the JAX venv):

* ``--init ogbench`` copies OGBench's initial actor arrays into our actor (``--init ours``
  keeps our seed's Xavier init);
* ``--batches ogbench`` trains on the very rows and actor goals OGBench's ``GCDataset.sample``
  drew (``observations[idxs]``, ``actions[idxs]``, goal ``observations[actor_goal_idxs]`` of
  the OGBench ``.npz`` ``--npz``); ``--batches ours`` on our buffer's batches (our run's stream);
  ``--batches ogbench-rule`` on batches drawn by OGBench's rule from our own generator
  (rows uniform over the valid states, goal ``round(u min(t + 1, T') + (1 - u) T')`` with
  ``T'`` the first index ``>= t`` that ``load_dataset(compact_dataset=True)`` marks terminal,
  i.e. each trajectory's next-to-last state): OGBench's distribution, another stream.

Each update is the recipe's own (``GCSLLoss`` on the batch, ``zero_grad``, ``backward``, fused
Adam ``step``). The script then reports, against OGBench's trained arrays, the largest absolute
difference of every parameter and of the clipped mean actions on 100k dataset (state, goal)
pairs, and per update the difference of the batch's per-dimension MSE (OGBench's ``actor/mse``
is half our loss: ours sums the 2 action dimensions), and evaluates the actor by our protocol
(``evaluate_on_goals`` on the run's 250 fixed test goals, seed ``--seed``) unless
``--eval-goals 0``. ``--offsets`` instead writes the goal-offset and row-position histograms
of 1M draws of our buffer and of OGBench's traced draws, and exits.

``python diagnostics/gcbc_shared_init.py --dataset-root DATA --npz DATA.npz --trace
trace_seed0.npz --run-dir OUT/shared-init --init ogbench --batches ogbench --out OUT/x.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_goalplan.recipes.engine import restore
from torchrl_goalplan.recipes.evaluation import evaluate_on_goals, success_row
from torchrl_goalplan.recipes.gcbc import GCBCConfig, GCBCRecipe

#: OGBench's GCActor arrays in our MLP's order (Flax Dense kernels are (in, out)).
FLAX_LAYERS = (
    "modules_actor/actor_net/Dense_0",
    "modules_actor/actor_net/Dense_1",
    "modules_actor/actor_net/Dense_2",
    "modules_actor/mean_net",
)


def load_flax_actor(actor: torch.nn.Module, trace: np.lib.npyio.NpzFile, prefix: str) -> None:
    """Copy OGBench's actor arrays ``prefix/<layer>/{kernel,bias}`` into ``actor`` in place.

    In place, so that the loss's functional parameters and Adam (which hold the same tensors)
    see them.
    """
    linears = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    assert len(linears) == len(FLAX_LAYERS), linears
    with torch.no_grad():
        for layer, name in zip(linears, FLAX_LAYERS, strict=True):
            kernel = torch.as_tensor(trace[f"{prefix}/{name}/kernel"])
            bias = torch.as_tensor(trace[f"{prefix}/{name}/bias"])
            assert layer.weight.shape == kernel.T.shape, (name, layer.weight.shape)
            layer.weight.copy_(kernel.T)
            layer.bias.copy_(bias)


def param_diffs(actor: torch.nn.Module, trace: np.lib.npyio.NpzFile, prefix: str) -> dict:
    """Max |ours - OGBench's| and OGBench's max |value| per layer's weight and bias."""
    linears = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    out = {}
    for layer, name in zip(linears, FLAX_LAYERS, strict=True):
        for mine, theirs in ((layer.weight, "kernel"), (layer.bias, "bias")):
            ref = trace[f"{prefix}/{name}/{theirs}"]
            ref = ref.T if theirs == "kernel" else ref
            d = np.abs(mine.detach().numpy() - ref)
            out[f"{name.split('/')[-1]}/{theirs}"] = {
                "max_abs_diff": float(d.max()),
                "max_abs_value": float(np.abs(ref).max()),
            }
    return out


def numpy_actor(trace: np.lib.npyio.NpzFile, prefix: str, x: np.ndarray) -> np.ndarray:
    """OGBench's clipped mean action from its arrays, in NumPy (tanh-approximated GELU)."""
    h = x
    for i, name in enumerate(FLAX_LAYERS):
        h = h @ trace[f"{prefix}/{name}/kernel"] + trace[f"{prefix}/{name}/bias"]
        if i < len(FLAX_LAYERS) - 1:
            h = 0.5 * h * (1 + np.tanh(np.sqrt(2 / np.pi) * (h + 0.044715 * h**3)))
    return np.clip(h, -1, 1)


class OGBenchRule:
    """OGBench's ``GCDataset`` draw for GCBC's config, on our own NumPy generator.

    Rows uniform over the valid states of the compact layout (``terminals == 0`` in the file);
    the actor goal ``round(u min(t + 1, T') + (1 - u) T')``, ``u ~ U[0, 1)``, with ``T'`` the
    first index ``>= t`` marked terminal after ``load_dataset(compact_dataset=True)`` (which
    marks each trajectory's last two states).
    """

    def __init__(self, terminals: np.ndarray, seed: int) -> None:
        self.valid = np.nonzero(terminals == 0)[0]
        compact = np.minimum(terminals + np.concatenate([terminals[1:], [1.0]]), 1.0)
        self.terminal_locs = np.nonzero(compact > 0)[0]
        self.rng = np.random.default_rng(seed)

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, goal_rows)``, each ``(n,)``."""
        idx = self.valid[self.rng.integers(len(self.valid), size=n)]
        final = self.terminal_locs[np.searchsorted(self.terminal_locs, idx)]
        u = self.rng.random(n)
        goal = np.round(np.minimum(idx + 1, final) * u + final * (1 - u)).astype(np.int64)
        return idx, goal


def offsets_report(recipe: GCBCRecipe, trace: np.lib.npyio.NpzFile, npz: str, draws: int) -> dict:
    """Goal offsets and row positions of our buffer's draws and of OGBench's traced ones."""
    ours_off, ours_pos, ours_rows, ours_mse = [], [], [], []
    n = 0
    while n < draws:
        b = recipe.buffer.sample()
        ours_off.append(b["goal_info", "offset"].numpy())
        ours_pos.append(b["step"].numpy())
        ours_rows.append(b["index"].numpy())
        x = np.concatenate([b["observation"].numpy(), b["desired_goal"].numpy()], axis=1)
        ours_mse.append(((numpy_actor(trace, "final", x) - b["action"].numpy()) ** 2).mean(1))
        n += b.shape[0]
    ours_off, ours_pos = np.concatenate(ours_off)[:draws], np.concatenate(ours_pos)[:draws]
    ours_rows, ours_mse = np.concatenate(ours_rows)[:draws], np.concatenate(ours_mse)[:draws]
    per_episode = 1002  # the exported layout: 1,001 transitions + the final state
    idx = trace["idxs"].reshape(-1)[:draws].astype(np.int64)
    goal = trace["actor_goal_idxs"].reshape(-1)[:draws].astype(np.int64)
    theirs_off, theirs_pos = goal - idx, idx % per_episode
    theirs_goal_pos = goal % per_episode
    file = np.load(npz)
    obs, act = file["observations"].astype(np.float32), file["actions"].astype(np.float32)
    valid = int((file["terminals"] == 0).sum())
    theirs_mse = np.concatenate(
        [
            ((numpy_actor(trace, "final", np.concatenate([obs[i], obs[g]], 1)) - act[i]) ** 2).mean(
                1
            )
            for i, g in zip(np.array_split(idx, 100), np.array_split(goal, 100), strict=True)
        ]
    )

    def summary(off, pos, goal_pos, rows, mse) -> dict:
        out = {
            "draws": int(off.size),
            "unique_rows": int(np.unique(rows).size),
            "mse_of_ogbench_final_actor": float(mse.mean()),
            "mse_sem": float(mse.std() / np.sqrt(mse.size)),
            "offset_min": int(off.min()),
            "offset_max": int(off.max()),
            "offset_mean": float(off.mean()),
            "offset_0": int((off == 0).sum()),
            "offset_hist_100": np.histogram(off, bins=np.arange(0, 1101, 100))[0].tolist(),
            "row_position_min": int(pos.min()),
            "row_position_max": int(pos.max()),
            "row_position_mean": float(pos.mean()),
            "rows_at_last_transition": int((pos == per_episode - 2).sum()),
            "row_position_hist_100": np.histogram(pos, bins=np.arange(0, 1101, 100))[0].tolist(),
        }
        out["goal_at_final_state"] = int((goal_pos == per_episode - 1).sum())
        out["goal_at_next_to_last_state"] = int((goal_pos == per_episode - 2).sum())
        return out

    # ours: goal = next state of transition j, so the goal state's position is step + offset
    ours_goal_pos = ours_pos + ours_off
    return {
        "ours": summary(ours_off, ours_pos, ours_goal_pos, ours_rows, ours_mse),
        "ogbench": summary(theirs_off, theirs_pos, theirs_goal_pos, idx, theirs_mse),
        "iid_expected_unique_rows": float(valid * (1 - np.exp(-draws / valid))),
        "note": "offset = goal state - row state; positions in 1,002-state episodes; mse: "
        "per dimension, of OGBench's trained actor on each sampler's draws",
    }


def evaluate(recipe: GCBCRecipe, result: dict, name: str) -> None:
    """The actor by our protocol (the run's fixed test goals), into ``result["eval"]``."""
    recipe.actor.eval()
    t1, c1 = time.perf_counter(), time.process_time()
    res = evaluate_on_goals(
        recipe.cfg.task, recipe.test_goals(), recipe.actor, settings=recipe.eval_settings()
    )
    row = success_row(name, res)
    result["eval"] = {
        k: row[k] for k in ("successes", "episodes", "success_rate", "per_task") if k in row
    }
    result["eval_s"], result["eval_cpu_s"] = time.perf_counter() - t1, time.process_time() - c1
    print(json.dumps(result["eval"]), flush=True)


def main(argv: list[str] | None = None) -> int:
    """Build our run, swap in OGBench's init and/or batches, train, compare, evaluate."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", required=True, help="our LeRobot folder of the data")
    p.add_argument("--npz", required=True, help="the same data as OGBench's .npz")
    p.add_argument("--trace", required=True, help="from reference/ogbench_gcbc_trace.py")
    p.add_argument("--run-dir", required=True, help="a fresh run folder (test goals, config)")
    p.add_argument("--task", default="pointmaze-medium-navigate-v0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="default: the trace's")
    p.add_argument(
        "--init",
        choices=("ours", "ogbench", "ogbench-final"),
        default="ogbench",
        help="ogbench-final: OGBench's trained actor, evaluated without training",
    )
    p.add_argument("--batches", choices=("ours", "ogbench", "ogbench-rule"), default="ogbench")
    p.add_argument("--eval-goals", type=int, default=250, help="0: no evaluation")
    p.add_argument("--offsets", type=int, default=0, help="> 0: histogram this many draws, exit")
    p.add_argument("--core", type=int, default=None, help="pin to this CPU")
    p.add_argument("--out", required=True, help="JSON results")
    args = p.parse_args(argv)
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})
    trace = np.load(args.trace)
    steps = args.steps or int(trace["idxs"].shape[0])
    if args.batches == "ogbench" and steps > trace["idxs"].shape[0]:
        raise SystemExit(f"the trace has {trace['idxs'].shape[0]} batches, not {steps}")
    cfg = GCBCConfig.from_sources(
        preset="ogbench",
        overrides={
            "task": args.task, "dataset_root": args.dataset_root, "run_dir": args.run_dir,
            "seed": args.seed, "steps": steps, "num_goals": max(args.eval_goals, 5),
        },
    )  # fmt: skip
    recipe = GCBCRecipe(cfg)
    restore(recipe)  # seeding and build(), as `train` does
    if args.offsets:
        result = offsets_report(recipe, trace, args.npz, args.offsets)
        Path(args.out).write_text(json.dumps(result, indent=1))
        print(json.dumps(result, indent=1))
        return 0
    actor, loss_fn, opt = recipe.actor, recipe.loss, recipe.optimizers["actor"]
    trained = {t.data_ptr() for t in loss_fn.actor_network_params.values(True, True)}
    if not all(p.data_ptr() in trained for p in actor.parameters()):
        raise SystemExit("the loss does not train the actor's own tensors")
    if args.init == "ogbench-final":  # OGBench's trained policy in our evaluation
        load_flax_actor(actor, trace, "final")
        result = {"init": args.init, "seed": args.seed, "trace": os.path.abspath(args.trace)}
        evaluate(recipe, result, f"ogbench-final-seed{args.seed}")
        Path(args.out).write_text(json.dumps(result, indent=1, default=float))
        return 0
    if args.init == "ogbench":
        load_flax_actor(actor, trace, "init")
    init_diffs = param_diffs(actor, trace, "init")

    file = np.load(args.npz)
    obs = torch.as_tensor(file["observations"].astype(np.float32))
    act = torch.as_tensor(file["actions"].astype(np.float32))
    rule = OGBenchRule(file["terminals"].astype(np.float32), args.seed)

    def batch_from(idx: np.ndarray, goal: np.ndarray) -> TensorDict:
        i, g = torch.as_tensor(idx, dtype=torch.long), torch.as_tensor(goal, dtype=torch.long)
        return TensorDict(
            {"observation": obs[i], "desired_goal": obs[g], "action": act[i]}, [len(idx)]
        )

    mse = np.empty(steps, np.float64)
    actor.train()
    t0, c0 = time.perf_counter(), time.process_time()
    for step in range(steps):
        if args.batches == "ours":
            out = recipe.update(step)
            mse[step] = float(out["loss_actor"]) / 2
            continue
        if args.batches == "ogbench":
            batch = batch_from(trace["idxs"][step], trace["actor_goal_idxs"][step])
        else:
            batch = batch_from(*rule.sample(cfg.batch_size))
        loss = loss_fn(batch)["loss_actor"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        mse[step] = float(loss.detach()) / 2  # per dimension, as OGBench's actor/mse
        if (step + 1) % 500 == 0:
            print(f"step {step + 1} mse {mse[step]:.5f} {time.perf_counter() - t0:.0f}s")
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0

    theirs_mse = trace["mse"][:steps].astype(np.float64)
    checkpoints = [s for s in (1, 10, 100, 500, 1000, 1500, 2000) if s <= steps]
    result: dict = {
        "init": args.init,
        "batches": args.batches,
        "seed": args.seed,
        "steps": steps,
        "trace": os.path.abspath(args.trace),
        "init_param_diffs_vs_ogbench": init_diffs,
        "mse_ours": {s: mse[s - 1] for s in checkpoints},
        "mse_ogbench": {s: float(theirs_mse[s - 1]) for s in checkpoints},
        "mse_window_means_ours": [float(mse[i : i + 500].mean()) for i in range(0, steps, 500)],
        "mse_window_means_ogbench": [
            float(theirs_mse[i : i + 500].mean()) for i in range(0, steps, 500)
        ],
        "train_s": train_s,
        "train_cpu_s": train_cpu,
    }
    if args.batches == "ogbench":
        d = np.abs(mse - theirs_mse)
        result["mse_abs_diff"] = {s: float(d[s - 1]) for s in checkpoints}
    if steps == trace["idxs"].shape[0]:
        result["final_param_diffs_vs_ogbench"] = param_diffs(actor, trace, "final")
        rng = np.random.default_rng(0)
        i = rng.integers(len(obs), size=100_000)
        j = rng.integers(len(obs), size=100_000)
        x = np.concatenate([obs[i].numpy(), obs[j].numpy()], axis=1)
        actor.eval()
        with torch.no_grad():
            td = TensorDict({"observation": obs[i], "desired_goal": obs[j]}, [len(i)])
            mine = actor(td)["action"].numpy()
        theirs = numpy_actor(trace, "final", x)
        diff = np.abs(mine - theirs)
        result["final_action_diff_vs_ogbench"] = {
            "pairs": len(i),
            "max_abs": float(diff.max()),
            "mean_abs": float(diff.mean()),
            "frac_above_0.1": float((diff.max(1) > 0.1).mean()),
        }
    print(json.dumps(result, indent=1, default=float), flush=True)
    if args.eval_goals:
        evaluate(recipe, result, f"gcbc-init_{args.init}-batches_{args.batches}")
    Path(args.out).write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
