"""Waypoint graph build time and the WaypointPlanner's per-step overhead (issue #31).

1. graph build for K nodes: farthest-point node selection from an N-row dataset, edge weighting
   (K^2 distances), all-pairs shortest paths (Floyd-Warshall in torch; SciPy's Dijkstra on the
   same pruned graph for comparison);
2. one env step of a GCSL-sized MLP actor (3 x 256, 29-d observation as the ant mazes, 2-d goal)
   alone and wrapped in the WaypointPlanner (Euclidean distance on the achieved goal, K nodes,
   replanning every step and every 10 steps), at 1 and 50 envs.

Runs on one core (``torch.set_num_threads(1)``, ``os.sched_setaffinity``); times are the
process's CPU time by default (``--clock cpu``: robust to other jobs on a shared core; ``--clock
wall`` for wall time), best of the repeats.

    python benchmarks/bench_waypoints.py              # full: 1k / 5k / 10k nodes
    python benchmarks/bench_waypoints.py --smoke      # tiny, a few seconds
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_goalplan.planners import (
    EuclideanDistance,
    WaypointGraph,
    WaypointPlanner,
    all_pairs_shortest_paths,
    nearest_nodes,
    pairwise_distances,
    select_nodes,
)


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def maze_dataset(n: int, obs_dim: int, seed: int = 0) -> TensorDict:
    """Random walks in a 2-D box (achieved goal = the first two observation entries)."""
    g = torch.Generator().manual_seed(seed)
    steps = 500
    episodes = max(1, n // steps)
    walk = torch.randn(episodes, steps, 2, generator=g).mul(0.1).cumsum(1)
    walk = walk + torch.rand(episodes, 1, 2, generator=g) * 5
    xy = walk.reshape(-1, 2)[:n]
    obs = torch.cat([xy, torch.randn(len(xy), obs_dim - 2, generator=g)], -1)
    return TensorDict(
        {
            "observation": obs,
            "achieved_goal": xy.clone(),
            "episode": torch.arange(episodes).repeat_interleave(steps)[: len(xy)],
            "step": torch.arange(steps).repeat(episodes)[: len(xy)],
        },
        [len(xy)],
    )


#: the clock: the process's CPU time (``--clock cpu``, the default: time the process spent
#: descheduled by other jobs on the core does not count) or wall time (``--clock wall``)
CLOCK = {"fn": time.process_time}


def timed(fn, repeats: int = 1):
    clock = CLOCK["fn"]
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return best, out


def bench_build(data: TensorDict, k: int, distance, max_edge: float, fw_limit: int) -> dict:
    t_sel, nodes = timed(lambda: select_nodes(data, k))
    t_edges, w = timed(
        lambda: pairwise_distances(distance, nodes["observation"], nodes["achieved_goal"])
    )
    t_map, _ = timed(lambda: nearest_nodes(data["achieved_goal"], nodes["achieved_goal"]))
    w = torch.where(w <= max_edge, w, torch.full_like(w, float("inf")))
    off = w.clone()
    off.fill_diagonal_(float("inf"))
    knn = torch.zeros_like(w, dtype=torch.bool).scatter_(
        1, off.topk(16, largest=False).indices, True
    )
    w = torch.where(knn, w, torch.full_like(w, float("inf")))
    w.fill_diagonal_(0.0)
    t_dij, (d_dij, _) = timed(lambda: all_pairs_shortest_paths(w, "dijkstra"))
    t_fw = float("nan")
    if k <= fw_limit:
        t_fw, (d_fw, _) = timed(lambda: all_pairs_shortest_paths(w, "floyd_warshall"))
        both = torch.isfinite(d_fw) & torch.isfinite(d_dij)
        assert torch.equal(torch.isfinite(d_fw), torch.isfinite(d_dij))
        assert torch.allclose(d_fw[both], d_dij[both], rtol=1e-4, atol=1e-3)
    edges = int(torch.isfinite(w).sum()) - k
    return dict(
        k=k, select=t_sel, edges=t_edges, map=t_map, fw=t_fw, dijkstra=t_dij, num_edges=edges
    )


def make_actor(obs_dim: int, goal_dim: int, action_dim: int, width: int = 256) -> TensorDictModule:
    net = nn.Sequential(
        nn.Linear(obs_dim + goal_dim, width),
        nn.ReLU(),
        nn.Linear(width, width),
        nn.ReLU(),
        nn.Linear(width, width),
        nn.ReLU(),
        nn.Linear(width, action_dim),
        nn.Tanh(),
    )

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, obs, goal):
            return self.net(torch.cat([obs, goal], -1))

    return TensorDictModule(Actor(), ["observation", "desired_goal"], ["action"])


def bench_step(graph, actor, data, envs: int, steps: int, replan_every: int, repeats: int):
    g = torch.Generator().manual_seed(envs)
    rows = torch.randint(len(data), (envs,), generator=g)
    goals = data["achieved_goal"][torch.randint(len(data), (envs,), generator=g)]
    td = TensorDict(
        {
            "observation": data["observation"][rows],
            "desired_goal": goals,
            "is_init": torch.zeros(envs, 1, dtype=torch.bool),
        },
        [envs],
    )
    wrapped = WaypointPlanner(actor, graph, reach=10.0, replan_every=replan_every)
    # the wrapper's own work: the same planner around a controller that does nothing
    noop = TensorDictModule(lambda obs: obs[..., :2], ["observation"], ["action"])
    alone = WaypointPlanner(noop, graph, reach=10.0, replan_every=replan_every)

    def run(policy):
        def go():
            for _ in range(steps):
                policy(td)

        return go

    with torch.no_grad():
        wrapped(td)  # warm-up
        alone(td)
        run(actor)()
        times = {"actor": float("inf"), "wrapped": float("inf"), "alone": float("inf")}
        for _ in range(repeats):  # interleaved
            for name, policy in (("actor", actor), ("wrapped", wrapped), ("alone", alone)):
                t, _ = timed(run(policy))
                times[name] = min(times[name], t / steps)
    return times


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes, a few seconds")
    p.add_argument("--nodes", type=int, nargs="*", default=None)
    p.add_argument("--dataset", type=int, default=None, help="dataset rows")
    p.add_argument("--fw-limit", type=int, default=5000, help="largest K for Floyd-Warshall")
    p.add_argument("--step-nodes", type=int, default=None, help="K of the per-step benchmark")
    p.add_argument("--core", type=int, default=0)
    p.add_argument("--skip-build", action="store_true", help="only the per-step table")
    p.add_argument("--envs", type=int, nargs="*", default=[1, 50], help="env batch sizes")
    p.add_argument("--every", type=int, nargs="*", default=[1, 10, 50], help="replan cadences")
    p.add_argument("--steps", type=int, default=50, help="steps per timed run")
    p.add_argument("--repeats", type=int, default=5, help="interleaved runs (best kept)")
    p.add_argument("--clock", choices=["cpu", "wall"], default="cpu", help="what is timed")
    args = p.parse_args(argv)
    CLOCK["fn"] = time.process_time if args.clock == "cpu" else time.perf_counter
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {args.core})
        except OSError:
            pass
    smoke = args.smoke
    nodes = args.nodes or ([200, 400] if smoke else [1000, 5000, 10000])
    n = args.dataset or (5000 if smoke else 200_000)
    step_k = args.step_nodes or (200 if smoke else 1000)
    obs_dim, goal_dim, action_dim = 29, 2, 8
    print(
        f"CPU: {cpu_name()}, 1 torch thread, core {args.core}; torch {torch.__version__}; "
        f"{args.clock} time; load average {os.getloadavg()[0]:.1f}"
    )
    data = maze_dataset(n, obs_dim)
    all_pairs_shortest_paths(torch.zeros(2, 2), "dijkstra")  # import SciPy before timing
    distance = EuclideanDistance(goal_indices=(0, 1), step_size=0.1)
    print(
        f"\n## graph build (dataset of {len(data)} rows, Euclidean distance, edges <= 10 steps)\n"
    )
    print(
        "| nodes K | select (FPS) s | edge weights s | map rows to nodes s | "
        "Floyd-Warshall s | Dijkstra (SciPy) s | edges |"
    )
    print("|---|---|---|---|---|---|---|")
    for k in [] if args.skip_build else nodes:
        r = bench_build(data, k, distance, 10.0, args.fw_limit)
        fw = "not run" if r["fw"] != r["fw"] else f"{r['fw']:.2f}"
        print(
            f"| {k} | {r['select']:.2f} | {r['edges']:.3f} | {r['map']:.2f} | {fw} | "
            f"{r['dijkstra']:.2f} | {r['num_edges']} |",
            flush=True,
        )
    graph = WaypointGraph.from_dataset(
        data, step_k, distance, max_edge_length=10.0, k_neighbors=16, method="dijkstra"
    )
    actor = make_actor(obs_dim, goal_dim, action_dim)
    steps, repeats = (5, 2) if smoke else (args.steps, args.repeats)
    print(f"\n## per-step time, 3 x 256 MLP actor, K = {step_k} nodes (ms per env step)\n")
    print(
        "| envs | replan every | actor ms | actor + waypoints ms | overhead | "
        "waypoints around a no-op controller ms |"
    )
    print("|---|---|---|---|---|---|")
    for envs in args.envs:
        for every in args.every:
            t = bench_step(graph, actor, data, envs, steps, every, repeats)
            over = t["wrapped"] / t["actor"] - 1
            print(
                f"| {envs} | {every} | {1e3 * t['actor']:.3f} | {1e3 * t['wrapped']:.3f} | "
                f"{100 * over:+.0f}% | {1e3 * t['alone']:.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
