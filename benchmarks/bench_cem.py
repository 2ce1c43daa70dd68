"""Speed of the goal-conditioned CEM planner at MBOLD's setting, against TorchRL's CEMPlanner.

Setting (MBOLD appendix A.2): 200 samples, 3 iterations, 10 elites, horizon 13, 4-d actions,
with the parts the ``mbold`` recipe plans with on Meta-World ``reach-v3``:

* model: :class:`~torchrl_goalplan.modules.state_predictor.ResidualStatePredictor` on the 36-d
  state (velocity features on, 256 x 256), rolled 13 steps inside the model;
* cost: the learned distance of :class:`~torchrl_goalplan.objectives.GCDistanceLoss`
  (``loss.distance``: actor, twin critics in one ``vmap`` call, min, Q -> steps) on the last
  predicted state, through :class:`~torchrl_goalplan.planners.CallableCost`.

Compared, in one run, interleaved, on the same networks:

* ``ours``: :class:`torchrl_goalplan.planners.GoalConditionedCEMPlanner` called as a policy on
  a TensorDict (``replan_every=1`` so every call optimises); ``ours+bf16`` with
  ``autocast_dtype=torch.bfloat16`` (model and cost matmuls in bfloat16, the state sum and the
  CEM statistics in float32); ``+compile`` variants with ``compile=True`` (``--compile``);
* ``torchrl``: :class:`torchrl.modules.CEMPlanner` on a
  :class:`~torchrl.envs.model_based.ModelBasedEnvBase` whose world model is one
  ``ResidualStatePredictor.step`` and whose reward is ``-distance`` at the final step (0 before:
  a step counter is part of the state); its reward module runs at every step, as TorchRL's
  summed-reward design needs;
* ``floor``: the model and cost forward passes alone (3 x model + cost at batch ``B * 200``);
  ``matmul fp32`` / ``matmul bf16``: only the ``nn.Linear`` matmuls of those passes, as plain
  ``x @ W`` chains at the same shapes: the throughput this machine reaches at those shapes.

The bfloat16 rows run only on CPUs with native bfloat16 matmuls (AVX512-BF16 / AMX; PyTorch
emulates them elsewhere, ~35x slower than float32) unless ``--bf16`` forces them.

Run: ``.venv/bin/python benchmarks/bench_cem.py`` (``--repeats``, ``--calls``, ``--compile``,
``--threads``, ``--batches``, ``--bf16``). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import CEMPlanner

from torchrl_goalplan.modules import GCStateActor, GCStateQValue, make_gc_actor, make_gc_qvalue
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.planners import MBOLD_INIT_STD, CallableCost, GoalConditionedCEMPlanner
from torchrl_goalplan.planners.common import cpu_has_native_bfloat16

OBS, GOAL, ACT, HIDDEN = 36, 3, 4, 256
N, ITERS, ELITES, H = 200, 3, 10, 13


class Distance(nn.Module):
    """``distance(s, g)`` of a :class:`GCDistanceLoss` on tensors (MBOLD's Eq. 3 cost)."""

    def __init__(self, loss: GCDistanceLoss):
        super().__init__()
        self.loss = loss

    def forward(self, state, goal):
        td = TensorDict(observation=state, desired_goal=goal, batch_size=state.shape[:1])
        return self.loss.distance(td)


class WorldStep(nn.Module):
    """One TorchRL env step: next state, goal copied, step count + 1, reward at the last step."""

    def __init__(self, model: ResidualStatePredictor, cost: CallableCost, horizon: int):
        super().__init__()
        self.model = model
        self.cost = cost
        self.horizon = horizon

    def forward(self, obs, goal, count, action):
        nxt = self.model.step(obs, action)
        count = count + 1
        flat = nxt.reshape(-1, OBS)
        c = self.cost(flat.unsqueeze(1), goal.reshape(-1, GOAL)).reshape(*nxt.shape[:-1], 1)
        reward = torch.where(count == self.horizon, -c, torch.zeros_like(c))
        return nxt, goal, count, reward


class GoalMBEnv(ModelBasedEnvBase):
    def __init__(self, world_model, device="cpu", batch_size=None):
        super().__init__(world_model, device=device, batch_size=batch_size)
        self.observation_spec = Composite(
            observation=Unbounded((OBS,)),
            desired_goal=Unbounded((GOAL,)),
            step_count=Unbounded((1,), dtype=torch.int64),
        )
        self.state_spec = self.observation_spec.clone()
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACT,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict=None, **kwargs):
        bs = self.batch_size
        return TensorDict(
            {
                "observation": torch.randn(*bs, OBS),
                "desired_goal": torch.randn(*bs, GOAL),
                "step_count": torch.zeros(*bs, 1, dtype=torch.int64),
            },
            bs,
        )


def linear_shapes(module: nn.Module) -> list[tuple[int, int]]:
    """``(in, out)`` of every ``nn.Linear`` of ``module``."""
    return [(m.in_features, m.out_features) for m in module.modules() if isinstance(m, nn.Linear)]


def best_times(fns: dict, calls: int, repeats: int) -> dict:
    """Best over ``repeats`` of the mean seconds per call over ``calls`` calls, per function.

    The functions are interleaved within each repeat, so that the load of a shared machine hits
    them alike.
    """
    for fn in fns.values():
        fn()  # warm-up (and compilation)
        fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / calls)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--calls", type=int, default=5)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: see docs)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (inductor)")
    parser.add_argument("--skip-torchrl", action="store_true")
    parser.add_argument("--bf16", action="store_true", help="run the bfloat16 variants anyway")
    parser.add_argument("--smoke", action="store_true", help="tiny: 1 env, 1 call, 1 repeat")
    args = parser.parse_args(argv)
    if args.smoke:
        args.repeats, args.calls, args.batches, args.compile = 1, 1, [1], False
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)

    half = OBS // 2
    model = ResidualStatePredictor(
        OBS, ACT, num_cells=(HIDDEN, HIDDEN), difference_indices=(range(half), range(half, OBS))
    )
    nn.init.normal_(model.net[-1].weight, std=0.01)  # an untrained model predicts s' = s
    actor = make_gc_actor(GCStateActor(OBS, GOAL, ACT, num_cells=(HIDDEN, HIDDEN)))
    qvalue = make_gc_qvalue(GCStateQValue(OBS, GOAL, ACT, num_cells=(HIDDEN, HIDDEN)))
    loss = GCDistanceLoss(actor, qvalue).eval()
    cost = CallableCost(Distance(loss))
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    common = dict(
        num_candidates=N, num_iterations=ITERS, num_elites=ELITES, horizon=H,
        init_std=MBOLD_INIT_STD,
    )  # fmt: skip
    bf16 = cpu_has_native_bfloat16() or args.bf16
    variants = {"ours": GoalConditionedCEMPlanner(model, cost, spec, replan_every=1, **common)}
    if bf16:
        variants["ours+bf16"] = GoalConditionedCEMPlanner(
            model, cost, spec, replan_every=1, autocast_dtype=torch.bfloat16, **common
        )
    if args.compile:
        dtypes = (("ours+compile", None), ("ours+compile+bf16", torch.bfloat16))
        for name, dt in dtypes[: 2 if bf16 else 1]:
            variants[name] = GoalConditionedCEMPlanner(
                model, cost, spec, replan_every=1, compile=True, autocast_dtype=dt, **common
            )
    world = TensorDictModule(
        WorldStep(model, cost, H),
        in_keys=["observation", "desired_goal", "step_count", "action"],
        out_keys=["observation", "desired_goal", "step_count", "reward"],
    )
    theirs = CEMPlanner(
        GoalMBEnv(world), planning_horizon=H, optim_steps=ITERS, num_candidates=N, top_k=ELITES
    )

    # FLOPs of one decision per env: I iterations x N rows x (h model steps + one cost call,
    # the cost = actor + two critics)
    model_shapes = linear_shapes(model)
    cost_shapes = linear_shapes(actor) + 2 * linear_shapes(qvalue)
    per_row = H * sum(i * o for i, o in model_shapes) + sum(i * o for i, o in cost_shapes)
    flops_per_env = 2 * ITERS * N * per_row
    rows, results = [], {}
    with torch.no_grad():
        for b in args.batches:
            td = TensorDict(
                {
                    "observation": torch.randn(b, OBS),
                    "desired_goal": torch.randn(b, GOAL),
                    "step_count": torch.zeros(b, 1, dtype=torch.int64),
                },
                [b],
            )
            obs_rep, goal_rep = torch.randn(b * N, OBS), torch.randn(b * N, GOAL)
            acts = torch.rand(b * N, H, ACT) * 2 - 1

            def floor(o=obs_rep, a=acts, g=goal_rep):
                for _ in range(ITERS):
                    cost(model(o, a), g)

            def matmuls(dtype, m=b * N):
                xs = {i: torch.randn(m, i, dtype=dtype) for i, _ in model_shapes + cost_shapes}
                ws = [torch.randn(i, o, dtype=dtype) for i, o in model_shapes]
                wc = [torch.randn(i, o, dtype=dtype) for i, o in cost_shapes]
                shapes_m, shapes_c = [i for i, _ in model_shapes], [i for i, _ in cost_shapes]

                def run():
                    for _ in range(ITERS):
                        for _ in range(H):
                            for i, w in zip(shapes_m, ws, strict=True):
                                xs[i] @ w
                        for i, w in zip(shapes_c, wc, strict=True):
                            xs[i] @ w

                return run

            fns = {"floor": floor, "matmul fp32": matmuls(torch.float32)}
            if bf16:
                fns["matmul bf16"] = matmuls(torch.bfloat16)
            for name, planner in variants.items():
                fns[name] = lambda p=planner, x=td: p(x.clone())
            if not args.skip_torchrl:
                fns["torchrl"] = lambda x=td: theirs(x.clone())
            times = best_times(fns, args.calls, args.repeats)
            results[b] = times
            for name, t in times.items():
                speed = f"{times['torchrl'] / t:.1f}x" if "torchrl" in times else "-"
                rows.append(
                    f"| {name} | {b} | {t * 1e3:.1f} | {b / t:.1f} | "
                    f"{b * flops_per_env / t / 1e9:.0f} | {t / times['floor']:.2f} | {speed} |"
                )

    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, N={N}, I={ITERS}, "
        f"K={ELITES}, h={H}, obs {OBS}, hidden {HIDDEN}, "
        f"{flops_per_env / 1e9:.2f} GFLOP per env decision (model + cost forward passes)"
    )
    print()
    print(
        "| variant | envs B | ms / call | env decisions / s | GFLOP/s (useful) "
        "| time / floor | speed-up vs torchrl |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(r)
    if 1 in results and 16 in results:
        print()
        for name in results[1]:
            ratio = results[16][name] / results[1][name]
            print(
                f"- {name}: 16 envs in one batch cost {ratio:.1f}x one env "
                f"({16 / ratio:.1f}x more env decisions per second)"
            )

    return 0


if __name__ == "__main__":
    sys.exit(main())
