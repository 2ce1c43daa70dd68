"""Cost of MBOLD's image pipeline at full size on this machine (for the full-scale estimate).

Times, with the networks the ``mbold-images`` recipe uses (the paper's conv critic and
actor, :class:`~torchrl_goalplan.modules.image_predictor.ConvActionConditionedPredictor` with
filters 32-64-128): one distance update (batch 32, CQL with 10 random actions), one predictor
update (16 windows of 14 frames, Eq. 1) and one CEM decision (200 candidates x 3 iterations,
h = 13, one env) in float32 and with ``autocast_dtype=torch.bfloat16``. Best of a few calls.

Run: ``.venv/bin/python benchmarks/bench_mbold_images.py``
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.modules import GCImageActor, GCImageQValue, make_gc_actor, make_gc_qvalue
from torchrl_goalplan.modules.image_predictor import ConvActionConditionedPredictor
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.planners import CallableCost, GoalConditionedCEMPlanner


def frames(*shape: int) -> torch.Tensor:
    """Random uint8 64x64 RGB frames of batch shape ``shape``."""
    return torch.randint(0, 256, (*shape, 64, 64, 3), dtype=torch.uint8)


def best(fn, repeats: int = 3) -> float:
    """Best wall time of ``fn`` over ``repeats`` calls, after one warm-up call."""
    fn()
    out = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


def main() -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    b = 32
    loss = GCDistanceLoss(make_gc_actor(GCImageActor(4)), make_gc_qvalue(GCImageQValue(4)))
    SoftUpdate(loss, eps=0.995)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    succ = torch.rand(b, 1) < 0.3
    td = TensorDict(
        {
            "pixels": frames(b),
            "goal_pixels": frames(b),
            "action": torch.rand(b, 4) * 2 - 1,
            ("next", "pixels"): frames(b),
            ("next", "goal_pixels"): frames(b),
            ("next", "reward"): succ.float(),
            ("next", "success"): succ,
            ("next", "terminated"): succ,
            ("next", "done"): succ,
        },
        [b],
    )

    def distance_update():
        out = loss(td)
        total = out["loss_qvalue"] + out["loss_cql"] + out["loss_actor"] + out["loss_alpha"]
        opt.zero_grad()
        total.backward()
        opt.step()

    predictor = ConvActionConditionedPredictor(4)
    pred_loss = MultiStepPredictionLoss(predictor, horizon=13, error_scale=torch.tensor(255.0))
    popt = torch.optim.Adam(predictor.parameters(), 1e-3)
    windows = TensorDict(
        observation=frames(16, 14), action=torch.rand(16, 14, 4), batch_size=[16, 14]
    )

    def predictor_update():
        out = pred_loss(windows)
        popt.zero_grad()
        out["loss_prediction"].backward()
        popt.step()

    print(f"distance update (batch 32): {best(distance_update):.3f} s")
    print(f"predictor update (16 x 14 frames): {best(predictor_update):.3f} s")
    loss.eval()
    predictor.eval()

    def distance(frame, goal):
        return loss.distance(TensorDict(pixels=frame, goal_pixels=goal, batch_size=frame.shape[:1]))

    obs, goal = frames(1), frames(1)
    for name, dtype in (("float32", None), ("bfloat16", torch.bfloat16)):
        planner = GoalConditionedCEMPlanner(
            predictor, CallableCost(distance), Bounded(-1.0, 1.0, shape=(4,)), autocast_dtype=dtype
        )

        def decide(p=planner):
            with torch.no_grad():
                p.plan(obs, goal)

        print(f"CEM decision (200 x 3, h 13, one env), {name}: {best(decide, 2):.2f} s")


if __name__ == "__main__":
    main()
