"""Speed of GOPlan's planner (torchrl_goalplan.planners.goplan.GOPlanPlanner) on this machine.

Paper setting: C = 20 candidates, 10 copies, K = 20 steps, a 512x512 MLP proposal policy (CGAN
generator with 64-d noise), 5 residual members of 256x256 MLP dynamics, Fetch-push-like sizes
(observation 25, goal 3, action 4). One decision = 1 + K policy and dynamics calls on
``B * C`` then ``B * C * 10`` rows.

For every configuration it reports the planner's decisions per second next to the "raw" rate:
the same sequence of matrix products (policy and dynamics forward passes on pre-made inputs of
the planner's shapes, nothing else), i.e. what the machine's matmul throughput allows, and the
GFLOP/s both reach. Two ensemble evaluations:

* ``gather``: every member evaluates every row and each row's member is gathered (the authors'
  code and ``DynamicsEnsemble.predict_sampled``), 5x the dynamics compute;
* ``grouped``: rows are randomly permuted and split into 5 equal groups, one member per group,
  so each row is computed once (balanced random assignment).

``lib-grouped`` / ``lib-sample``: the package's own modules instead of the stand-ins above,
a :class:`~torchrl_goalplan.modules.cgan.CGANGenerator` (512x512, batch norm, eval mode) and a
:class:`~torchrl_goalplan.modules.dynamics_ensemble.DynamicsEnsemble` (5 x 256x256) with
``mode="grouped"`` (:meth:`predict_grouped`) or ``mode="sample"`` (every member, then gather);
their raw rate is the stand-ins' ``grouped`` / ``gather`` one. In the ``bfloat16`` rows the
library modules stay float32 and the planner runs them under its ``autocast_dtype`` option.

``bfloat16`` stores the two networks' weights in bfloat16 (inputs cast at their entry, outputs
cast back): the planner's states, rewards and weights stay float32.

The default ``--dtypes`` include ``bfloat16`` only on CPUs with native bfloat16 matmuls
(AVX512-BF16 / AMX): elsewhere PyTorch emulates them, far slower than float32.

Run: ``.venv/bin/python benchmarks/bench_goplan_planner.py`` (``--help`` for options). The
machine may be shared: each number is the best of ``--repeats`` timings.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import torch
from torch import nn
from torchrl.data import Bounded

from torchrl_goalplan.modules.cgan import CGANGenerator
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.planners.common import cpu_has_native_bfloat16
from torchrl_goalplan.planners.goplan import AchievedGoalThresholdReward, GOPlanPlanner

OBS, GOAL, ACT, NOISE = 25, 3, 4, 64
RAW_MODE = {"lib-grouped": "grouped", "lib-sample": "gather"}  # library mode -> stand-in


class Generator(nn.Module):
    """CGAN-generator-like proposal: MLP([s, g, z]) -> tanh, z ~ N(0, I) drawn inside."""

    def __init__(self, hidden=512, dtype=torch.float32):
        super().__init__()
        self.dtype = dtype
        self.net = nn.Sequential(
            nn.Linear(OBS + GOAL + NOISE, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, ACT),
            nn.Tanh(),
        ).to(dtype)

    def forward(self, obs, goal):
        z = torch.randn(obs.shape[0], NOISE, dtype=obs.dtype)  # (normal_ is slow in bf16)
        x = torch.cat([obs, goal, z], -1).to(self.dtype)
        return self.net(x).to(obs.dtype)


class Ensemble(nn.Module):
    """``N`` residual 256x256 MLPs with stacked weights; ``predict_all`` and ``forward``."""

    def __init__(self, members=5, hidden=256, mode="grouped", dtype=torch.float32):
        super().__init__()
        dims = [OBS + ACT, hidden, hidden, OBS]
        self.w = nn.ParameterList(
            [
                nn.Parameter(torch.randn(members, i, o, dtype=dtype) / math.sqrt(i))
                for i, o in zip(dims, dims[1:], strict=False)
            ]
        )
        self.b = nn.ParameterList(
            [nn.Parameter(torch.zeros(members, 1, o, dtype=dtype)) for o in dims[1:]]
        )
        self.members, self.mode, self.dtype = members, mode, dtype

    def _mlp(self, x):  # x: (N, R, in) -> (N, R, OBS)
        for i, (w, b) in enumerate(zip(self.w, self.b, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.w) - 1:
                x = torch.relu(x)
        return x

    def predict_all(self, obs, act):
        x = torch.cat([obs.to(self.dtype), act.to(self.dtype)], -1)
        return obs + self._mlp(x.unsqueeze(0).expand(self.members, *x.shape)).to(obs.dtype)

    def forward(self, obs, act):
        m, n = obs.shape[0], self.members
        if self.mode == "gather":
            preds = self.predict_all(obs, act)
            idx = torch.randint(n, (m,)).view(1, m, 1).expand(1, m, OBS)
            return preds.gather(0, idx).squeeze(0)
        x = torch.cat([obs.to(self.dtype), act.to(self.dtype)], -1)
        per = -(-m // n)
        perm = torch.randperm(per * n) % m  # pad by repeating rows when n does not divide m
        y = self._mlp(x[perm].view(n, per, -1)).reshape(per * n, OBS)
        out = torch.empty_like(obs)
        out[perm] = y.to(obs.dtype)  # padded rows write a duplicate of a real row
        return obs + out


def raw_passes(policy, ens, b, c, h, k):
    """The planner's matrix products on pre-made inputs, nothing else."""
    shapes = [b * c] + [b * c * h] * k
    rows = (lambda r: -(-r // ens.members)) if ens.mode == "grouped" else (lambda r: r)
    dt = ens.dtype
    inputs = [
        (
            torch.randn(r, OBS + GOAL + NOISE, dtype=dt),
            torch.randn(ens.members, rows(r), OBS + ACT, dtype=dt),
        )
        for r in shapes
    ]

    def run():
        for p_in, d_in in inputs:
            policy.net(p_in)
            ens._mlp(d_in)

    return run


def flops(b, c, h, k, mode, members=5):
    rows = b * c + b * c * h * k
    pol = 2 * ((OBS + GOAL + NOISE) * 512 + 512 * 512 + 512 * ACT)
    dyn = 2 * ((OBS + ACT) * 256 + 256 * 256 + 256 * OBS) * (members if mode == "gather" else 1)
    return rows * (pol + dyn)


def best_times(fns, repeats, min_time=0.2):
    """Best seconds per call of each function, timed in turns so that they share the load."""
    for fn in fns:
        fn()  # warm-up
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            n, t0 = 0, time.perf_counter()
            while True:
                fn()
                n += 1
                dt = time.perf_counter() - t0
                if dt >= min_time:
                    break
            best[i] = min(best[i], dt / n)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 16])
    parser.add_argument(
        "--modes", nargs="+", default=["grouped", "gather", "lib-grouped", "lib-sample"]
    )
    native_bf16 = cpu_has_native_bfloat16()
    parser.add_argument(
        "--dtypes", nargs="+", default=["float32", "bfloat16"] if native_bf16 else ["float32"]
    )
    parser.add_argument("--repeats", type=int, default=10, help="timing rounds")
    parser.add_argument("--candidates", type=int, default=20)
    parser.add_argument("--copies", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--smoke", action="store_true", help="tiny: 1 env, C=4, 2 copies, K=3, 1 round, float32"
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.envs, args.repeats, args.dtypes = [1], 1, ["float32"]
        args.candidates, args.copies, args.horizon = 4, 2, 3
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    c, h, k = args.candidates, args.copies, args.horizon
    configs, fns = [], []
    for dtype in args.dtypes:
        policy = Generator(dtype=getattr(torch, dtype)).eval()
        for mode in args.modes:
            raw_mode = RAW_MODE.get(mode, mode)
            ens = Ensemble(mode=raw_mode, dtype=getattr(torch, dtype)).eval()
            plan_policy, plan_ens, autocast = policy, ens, None
            if mode.startswith("lib-"):
                # the package's float32 modules; "bfloat16" = the planner's autocast option
                plan_policy = CGANGenerator(OBS, GOAL, ACT, noise_dim=NOISE).eval()
                plan_ens = DynamicsEnsemble(OBS, ACT, mode=mode[4:]).eval()
                autocast = None if dtype == "float32" else getattr(torch, dtype)
            planner = GOPlanPlanner(
                plan_policy,
                plan_ens,
                AchievedGoalThresholdReward(goal_indices=slice(3, 6), threshold=0.05),
                num_candidates=c,
                num_copies=h,
                horizon=k,
                kappa=2.0,
                action_spec=Bounded(-1.0, 1.0, shape=(ACT,)),
                autocast_dtype=autocast,
            )
            for b in args.envs:
                obs, goal = torch.randn(b, OBS), torch.randn(b, GOAL)
                raw = raw_passes(policy, ens, b, c, h, k)

                def plan(obs=obs, goal=goal, planner=planner):
                    planner.plan(obs, goal)

                configs.append((dtype, mode, b))
                fns += [plan, raw]
    # every configuration is timed once per round, rounds repeated: all share the machine's load
    with torch.inference_mode():
        times = best_times(fns, args.repeats)
    rows = [
        (*cfg, times[2 * i], times[2 * i + 1], flops(cfg[2], c, h, k, RAW_MODE.get(cfg[1], cfg[1])))
        for i, cfg in enumerate(configs)
    ]
    print(
        f"GOPlan planner, C={c}, copies={h}, K={k}, obs {OBS} goal {GOAL} action {ACT}, "
        f"policy 512x512, 5 x 256x256 dynamics, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, CPU capability "
        f"{torch.backends.cpu.get_cpu_capability()}, native bfloat16 {native_bf16}\n"
    )
    print(
        "| dtype | ensemble | envs | planner ms/step | env-decisions/s | raw matmul ms | "
        "raw decisions/s | planner GFLOP/s | raw GFLOP/s | planner / raw time | vs 1 env |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    single = {(d, m): tp for d, m, b, tp, _, _ in rows if b == 1}
    for dtype, mode, b, tp, tr, f in rows:
        rel = tp / single[(dtype, mode)] if (dtype, mode) in single else float("nan")
        print(
            f"| {dtype} | {mode} | {b} | {tp * 1e3:.1f} | {b / tp:.1f} | {tr * 1e3:.1f} | "
            f"{b / tr:.1f} | {f / tp / 1e9:.1f} | {f / tr / 1e9:.1f} | {tp / tr:.2f} | {rel:.2f}x |"
        )

    return 0


if __name__ == "__main__":
    sys.exit(main())
