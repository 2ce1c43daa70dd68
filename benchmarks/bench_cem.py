"""Speed of the goal-conditioned CEM planner at MBOLD's setting, against TorchRL's CEMPlanner.

Setting (MBOLD appendix A.2): 200 samples, 3 iterations, 10 elites, horizon 13, 4-d actions.
Model: a residual MLP on a 39-d state (Meta-World's size), ``s' = s + f([s, a])`` with
``f`` = 43 -> 256 -> 256 -> 39 (ReLU), rolled 13 steps inside the model. Cost: MBOLD's
``-Q(s_h, pi(s_h, g), g)`` with an actor 78 -> 256 -> 256 -> 4 (tanh) and a critic
82 -> 256 -> 256 -> 1, on the last predicted state.

Compared, in one run on the same networks:

* ``ours``: :class:`torchrl_goalplan.planners.GoalConditionedCEMPlanner` called as a policy on
  a TensorDict (``replan_every=1`` so every call optimises);
* ``torchrl``: :class:`torchrl.modules.CEMPlanner` on a
  :class:`~torchrl.envs.model_based.ModelBasedEnvBase` whose world model is one step of the same
  residual MLP and whose reward is ``-cost`` at the final step (0 before: a step counter is
  part of the state); its reward module runs at every step, as TorchRL's summed-reward design
  needs;
* ``floor``: the raw forward passes alone (3 x model + cost at batch ``B * 200``), i.e. the
  matmul throughput this machine reaches at those shapes; ``overhead = ours / floor - 1``.

Run: ``.venv/bin/python benchmarks/bench_cem.py`` (``--repeats``, ``--calls``, ``--compile``,
``--threads``). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import CEMPlanner

from torchrl_goalplan.planners import GoalConditionedCEMPlanner, QValueCost

OBS, ACT, HIDDEN = 39, 4, 256
N, ITERS, ELITES, H = 200, 3, 10, 13


def mlp(i, o, act_last=None):
    layers = [nn.Linear(i, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU()]
    layers.append(nn.Linear(HIDDEN, o))
    if act_last is not None:
        layers.append(act_last)
    return nn.Sequential(*layers)


class ResidualStep(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = mlp(OBS + ACT, OBS)

    def forward(self, s, a):
        return s + self.net(torch.cat([s, a], -1))


class StateModel(nn.Module):
    """Predicts h future states at once: (M, D), (M, h, A) -> (M, h, D)."""

    def __init__(self, step: ResidualStep):
        super().__init__()
        self.step = step

    def forward(self, obs, actions):
        out = []
        s = obs
        for t in range(actions.shape[1]):
            s = self.step(s, actions[:, t])
            out.append(s)
        return torch.stack(out, 1)


class Actor(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = mlp(2 * OBS, ACT, nn.Tanh())

    def forward(self, s, g):
        return self.net(torch.cat([s, g], -1))


class Critic(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = mlp(2 * OBS + ACT, 1)

    def forward(self, s, a, g):
        return self.net(torch.cat([s, a, g], -1))


class WorldStep(nn.Module):
    """One TorchRL env step: next state, goal copied, step count + 1, reward at the last step."""

    def __init__(self, step: ResidualStep, cost: QValueCost, horizon: int):
        super().__init__()
        self.step = step
        self.cost = cost
        self.horizon = horizon

    def forward(self, obs, goal, count, action):
        nxt = self.step(obs, action)
        count = count + 1
        flat = nxt.reshape(-1, OBS)
        c = self.cost(flat.unsqueeze(1), goal.reshape(-1, OBS)).reshape(*nxt.shape[:-1], 1)
        reward = torch.where(count == self.horizon, -c, torch.zeros_like(c))
        return nxt, goal, count, reward


class GoalMBEnv(ModelBasedEnvBase):
    def __init__(self, world_model, device="cpu", batch_size=None):
        super().__init__(world_model, device=device, batch_size=batch_size)
        self.observation_spec = Composite(
            observation=Unbounded((OBS,)),
            desired_goal=Unbounded((OBS,)),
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
                "desired_goal": torch.randn(*bs, OBS),
                "step_count": torch.zeros(*bs, 1, dtype=torch.int64),
            },
            bs,
        )


def linear_macs(module: nn.Module) -> int:
    """Multiply-accumulates per input row of all ``nn.Linear`` layers of ``module``."""
    return sum(m.in_features * m.out_features for m in module.modules() if isinstance(m, nn.Linear))


def best_times(fns: dict, calls: int, repeats: int) -> dict:
    """Best over ``repeats`` of the mean seconds per call over ``calls`` calls, per function.

    The functions are interleaved within each repeat, so that the load of a shared machine hits
    them alike.
    """
    for fn in fns.values():
        fn()  # warm-up (and compilation)
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / calls)
    return best


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--calls", type=int, default=5)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: see docs)")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (inductor)")
    parser.add_argument("--skip-torchrl", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    step = ResidualStep()
    model = StateModel(step)
    cost = QValueCost(Critic(), Actor())
    for p in list(model.parameters()) + list(cost.parameters()):
        p.requires_grad_(False)
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    common = dict(num_candidates=N, num_iterations=ITERS, num_elites=ELITES, horizon=H)
    ours = GoalConditionedCEMPlanner(model, cost, spec, replan_every=1, **common)
    variants = {"ours": ours}
    if args.compile:
        variants["ours+compile"] = GoalConditionedCEMPlanner(
            model, cost, spec, replan_every=1, compile=True, **common
        )
    world = TensorDictModule(
        WorldStep(step, cost, H),
        in_keys=["observation", "desired_goal", "step_count", "action"],
        out_keys=["observation", "desired_goal", "step_count", "reward"],
    )
    env = GoalMBEnv(world)
    theirs = CEMPlanner(env, planning_horizon=H, optim_steps=ITERS, num_candidates=N, top_k=ELITES)

    # FLOPs of one decision per env: I iterations x N rows x (h model steps + one cost call)
    flops_per_env = 2 * ITERS * N * (H * linear_macs(step) + linear_macs(cost))
    rows = []
    results = {}
    with torch.no_grad():
        for b in args.batches:
            td = TensorDict(
                {
                    "observation": torch.randn(b, OBS),
                    "desired_goal": torch.randn(b, OBS),
                    "step_count": torch.zeros(b, 1, dtype=torch.int64),
                },
                [b],
            )
            obs_rep = torch.randn(b * N, OBS)
            goal_rep = torch.randn(b * N, OBS)
            acts = torch.rand(b * N, H, ACT) * 2 - 1

            def floor(o=obs_rep, a=acts, g=goal_rep):
                for _ in range(ITERS):
                    cost(model(o, a), g)

            fns = {"floor": floor}
            for name, planner in variants.items():
                fns[name] = lambda p=planner, x=td: p(x.clone())
            if not args.skip_torchrl:
                fns["torchrl"] = lambda x=td: theirs(x.clone())
            times = best_times(fns, args.calls, args.repeats)
            t_floor = times.pop("floor")
            results[b] = times
            for name, t in times.items():
                over = f"{t / t_floor - 1:+.0%}" if name.startswith("ours") else "-"
                speed = f"{times['torchrl'] / t:.1f}x" if "torchrl" in times else "-"
                rows.append(
                    f"| {name} | {b} | {t * 1e3:.1f} | {b / t:.1f} | {t_floor * 1e3:.1f} | "
                    f"{b * flops_per_env / t_floor / 1e9:.0f} | {over} | "
                    f"{speed if name != 'torchrl' else '1.0x'} |"
                )

    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, N={N}, I={ITERS}, "
        f"K={ELITES}, h={H}, obs {OBS}, hidden {HIDDEN}, "
        f"{flops_per_env / 1e9:.2f} GFLOP per env decision (model + cost forward passes)"
    )
    print()
    print(
        "| planner | envs B | ms / call | env decisions / s | floor ms | floor GFLOP/s "
        "| overhead vs floor | speed-up vs torchrl |"
    )
    print("|---|---|---|---|---|---|---|---|")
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


if __name__ == "__main__":
    main()
