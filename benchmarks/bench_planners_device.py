"""The three library planners at the papers' settings, per device and number of envs, one run.

For ``benchmarks/device_check.sh`` (issue #13): the same planners on the CPU and on a GPU, side
by side, for 1, 16, 64 and 256 envs. Settings (randomly initialised networks of the papers'
sizes):

* **CEM** (MBOLD): :class:`~torchrl_goalplan.planners.GoalConditionedCEMPlanner`, 200
  candidates, 3 iterations, 10 elites, horizon 13, a 256x256 residual state predictor and
  MBOLD's learned distance (TD3 actor + twin critics, 256x256) as the cost; observation 36,
  goal 3, action 4 (``bench_cem.py``'s sizes).
* **GOPlan**: :class:`~torchrl_goalplan.planners.GOPlanPlanner`, 20 candidates x 10 copies,
  20 steps, a 512x512 CGAN generator proposal and a 5 x 256x256 dynamics ensemble
  (``mode="grouped"``); FetchPush sizes (observation 25, goal 3, action 4).
* **TAP**: :class:`~torchrl_goalplan.planners.LatentBeamPlanner`, horizon 15, beam 64 x
  expansion 4, Hopper sizes (observation 11, action 3), the default VQ-VAE and a 512-wide
  prior.

Each row is the best of ``--repeats`` timed decisions after one warm-up decision, with
``torch.cuda.synchronize()`` around CUDA timings. ``--bf16`` adds rows with the planners'
``autocast_dtype=torch.bfloat16`` on CUDA (never on a CPU without native bfloat16, where
:func:`~torchrl_goalplan.planners.common.cpu_has_native_bfloat16` measures it slower).

Run: ``python benchmarks/bench_planners_device.py --devices cpu cuda --envs 1 16 64 256``.
Prints a markdown table (``--out FILE`` also writes it).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torchrl.data import Bounded

sys.path.insert(0, str(Path(__file__).parent))
from bench_cem import ACT, ELITES, GOAL, HIDDEN, ITERS, OBS, Distance, H, N  # noqa: E402
from bench_training import cpu_model  # noqa: E402

from torchrl_goalplan.modules import (  # noqa: E402
    GCStateActor,
    GCStateQValue,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.modules.cgan import CGANGenerator  # noqa: E402
from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble  # noqa: E402
from torchrl_goalplan.modules.latent_prior import LatentPrior  # noqa: E402
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor  # noqa: E402
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE  # noqa: E402
from torchrl_goalplan.objectives import GCDistanceLoss  # noqa: E402
from torchrl_goalplan.planners import (  # noqa: E402
    MBOLD_INIT_STD,
    CallableCost,
    GoalConditionedCEMPlanner,
    LatentBeamPlanner,
)
from torchrl_goalplan.planners.common import cpu_has_native_bfloat16  # noqa: E402
from torchrl_goalplan.planners.goplan import (  # noqa: E402
    AchievedGoalThresholdReward,
    GOPlanPlanner,
)

GP_OBS, GP_GOAL, GP_ACT = 25, 3, 4
TAP_OBS, TAP_ACT = 11, 3


def cem_planner(device: torch.device, autocast: torch.dtype | None) -> Callable:
    """MBOLD's CEM with the learned distance; returns ``plan(num_envs)``."""
    model = ResidualStatePredictor(OBS, ACT, num_cells=(HIDDEN, HIDDEN))
    torch.nn.init.normal_(model.net[-1].weight, std=0.01)
    actor = make_gc_actor(GCStateActor(OBS, GOAL, ACT, num_cells=(HIDDEN, HIDDEN)))
    qvalue = make_gc_qvalue(GCStateQValue(OBS, GOAL, ACT, num_cells=(HIDDEN, HIDDEN)))
    loss = GCDistanceLoss(actor, qvalue).eval().to(device)
    planner = GoalConditionedCEMPlanner(
        model.to(device),
        CallableCost(Distance(loss)),
        Bounded(-1.0, 1.0, shape=(ACT,), device=device),
        num_candidates=N,
        num_iterations=ITERS,
        num_elites=ELITES,
        horizon=H,
        replan_every=1,
        init_std=MBOLD_INIT_STD,
        autocast_dtype=autocast,
    )

    def plan(b: int) -> Callable[[], object]:
        obs, goal = torch.randn(b, OBS, device=device), torch.randn(b, GOAL, device=device)
        return lambda: planner.plan(obs, goal)

    return plan


def goplan_planner(device: torch.device, autocast: torch.dtype | None) -> Callable:
    """GOPlan's ensemble MPC with CGAN proposals; returns ``plan(num_envs)``."""
    policy = CGANGenerator(GP_OBS, GP_GOAL, GP_ACT, noise_dim=64).eval().to(device)
    dynamics = DynamicsEnsemble(GP_OBS, GP_ACT, mode="grouped").eval().to(device)
    planner = GOPlanPlanner(
        policy,
        dynamics,
        AchievedGoalThresholdReward(goal_indices=slice(3, 6), threshold=0.05),
        num_candidates=20,
        num_copies=10,
        horizon=20,
        kappa=2.0,
        action_spec=Bounded(-1.0, 1.0, shape=(GP_ACT,), device=device),
        autocast_dtype=autocast,
    )

    def plan(b: int) -> Callable[[], object]:
        obs = torch.randn(b, GP_OBS, device=device)
        goal = torch.randn(b, GP_GOAL, device=device)
        return lambda: planner.plan(obs, goal)

    return plan


def tap_planner(device: torch.device, autocast: torch.dtype | None) -> Callable:
    """TAP's latent beam search; returns ``plan(num_envs)``."""
    vqvae = TrajectoryVQVAE(TAP_OBS, TAP_ACT).eval().to(device)
    prior = LatentPrior(TAP_OBS, 512, max_codes=vqvae.num_latents).eval().to(device)
    planner = LatentBeamPlanner(
        vqvae, prior, horizon=15, beam_width=64, expansion=4, autocast_dtype=autocast
    )

    def plan(b: int) -> Callable[[], object]:
        obs = torch.randn(b, TAP_OBS, device=device)
        return lambda: planner.plan(obs)

    return plan


PLANNERS = {"CEM (MBOLD)": cem_planner, "GOPlan": goplan_planner, "TAP": tap_planner}


def best_seconds(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    """Best wall time of ``fn`` over ``repeats`` calls after one warm-up (synchronised)."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    fn()
    sync()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t0)
    return best


def machine() -> str:
    """One line naming the CPU, the GPU if any, torch and the thread count."""
    cpu = cpu_model()
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA device"
    return (
        f"{cpu} ({os.cpu_count()} cores, {torch.get_num_threads()} torch threads); {gpu}; "
        f"torch {torch.__version__}"
    )


def main(argv: list[str] | None = None) -> int:
    """Times every planner on every device and env count; prints the markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--planners", nargs="+", default=list(PLANNERS), choices=list(PLANNERS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cpu-max-envs", type=int, default=64, help="largest env count on CPU")
    parser.add_argument("--bf16", action="store_true", help="also bfloat16 autocast on CUDA")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--out", type=str, default="", help="also write the table here")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: 1 env, 1 repeat (CUDA rows only where CUDA is present)",
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.envs, args.repeats, args.cpu_max_envs = [1], 1, 1
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    devices = [d for d in args.devices if d != "cuda" or torch.cuda.is_available()]
    lines = [
        f"Machine: {machine()}",
        "",
        "| planner | device | dtype | envs | ms / decision | env-decisions / s | vs 1 env |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in args.planners:
        for dev in devices:
            device = torch.device(dev)
            dtypes: list[torch.dtype | None] = [None]
            if args.bf16 and (device.type == "cuda" or cpu_has_native_bfloat16()):
                dtypes.append(torch.bfloat16)
            for autocast in dtypes:
                plan = PLANNERS[name](device, autocast)
                first = None
                for b in args.envs:
                    if device.type == "cpu" and b > args.cpu_max_envs:
                        continue
                    with torch.inference_mode():
                        dt = best_seconds(plan(b), device, args.repeats)
                    first = first or dt
                    dtype = "bf16 autocast" if autocast else "float32"
                    lines.append(
                        f"| {name} | {dev} | {dtype} | {b} | {dt * 1e3:.2f} | {b / dt:.1f} | "
                        f"{dt / first:.2f}x |"
                    )
    if "cuda" in args.devices and "cuda" not in devices:
        lines.append("\n(no CUDA device here: the cuda rows were skipped)")
    table = "\n".join(lines)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")

    return 0


if __name__ == "__main__":
    sys.exit(main())
