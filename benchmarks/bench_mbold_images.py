"""Cost of MBOLD's image pipeline, before and after its shortcuts, side by side in one run.

Three costs, each timed for the plain computation ("before") and with the shortcut ("after"),
interleaved call by call so that both see the same machine load (best of ``--repeats``):

* **distance update** (batch ``--batch``, the paper's conv critic and actor, CQL with 10 random
  actions, Adam): CQL's 11 actions re-encoding the image pair for each action
  (``GCImageQValue.scores_action_candidates = False``) against one encoding per pair and critic;
  then, both with one encoding, the twin critics in one ``vmap`` call (TorchRL's default)
  against one after the other (``deactivate_vmap=True``);
* **predictor update** (16 windows of ``h + 1`` frames, Eq. 1):
  :class:`~torchrl_goalplan.modules.ConvActionConditionedPredictor` (fed back its own frames)
  against :class:`~torchrl_goalplan.modules.ConvLatentActionPredictor` (rolled out in its
  state, same layers);
* **conv layout** (the critic's encoder, forward and backward on 4 x ``--batch`` image pairs,
  CQL's four passes of one update): the NCHW-contiguous input against the channels-last one
  that the networks build (``permute`` of the HWC images, no copy), which oneDNN's CPU
  convolutions prefer;
* **torch.compile** of the same encoder, forward and backward, and of the latent predictor's
  update (each compilation is timed apart, in its first call);
* **CEM decision** (``--candidates`` x 3 iterations, ``h`` = 13, ``--envs`` envs, scored by the
  learned distance of the last predicted frame): the frame predictor, every frame decoded for
  every candidate, against the latent predictor, each env's frame encoded once and only the
  last frame decoded.

Run: ``python benchmarks/bench_mbold_images.py [--image-size 64] [--filters 32 64 128]
[--candidates 200] [--envs 1] [--threads 1] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.modules import (
    ConvActionConditionedPredictor,
    ConvLatentActionPredictor,
    GCConvEncoder,
    GCImageActor,
    GCImageQValue,
    make_gc_actor,
    make_gc_qvalue,
)
from torchrl_goalplan.objectives import GCDistanceLoss
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.planners import MBOLD_INIT_STD, CallableCost, GoalConditionedCEMPlanner

sys.path.insert(0, str(Path(__file__).parent))
from bench_training import cpu_model  # noqa: E402


def frames(size: int, *shape: int) -> torch.Tensor:
    """Random uint8 RGB frames of batch shape ``shape``."""
    return torch.randint(0, 256, (*shape, size, size, 3), dtype=torch.uint8)


def side_by_side(before: Callable[[], None], after: Callable[[], None], repeats: int) -> tuple:
    """Best wall times of ``before`` and ``after``, called alternately after one warm-up each."""
    before()
    after()
    best = [float("inf"), float("inf")]
    for _ in range(repeats):
        for i, fn in enumerate((before, after)):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return tuple(best)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--filters", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--envs", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=13)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--skip",
        nargs="*",
        default=[],
        choices=["distance", "layout", "compile", "predictor", "cem"],
    )
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: 48 px, small filters, batch 4, 12 candidates, h = 6, no compile",
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.image_size, args.filters, args.batch, args.candidates = 48, [8, 8, 8], 4, 12
        args.horizon, args.repeats, args.skip = 6, 1, [*args.skip, "compile"]
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    size, b, h = args.image_size, args.batch, args.horizon
    print(f"# {cpu_model()}, torch {torch.__version__}, {args.threads} thread(s)")
    print(
        f"# images {size}x{size}, predictor filters {tuple(args.filters)}, h = {h}, "
        f"best of {args.repeats}"
    )
    print("| cost | before (s) | after (s) | speed-up |")
    print("|---|---|---|---|")

    def row(name: str, before: float, after: float) -> None:
        print(f"| {name} | {before:.3f} | {after:.3f} | {before / after:.1f}x |", flush=True)

    loss = GCDistanceLoss(
        make_gc_actor(GCImageActor(4, encoder=GCConvEncoder(size))),
        make_gc_qvalue(GCImageQValue(4, encoder=GCConvEncoder(size))),
    )
    SoftUpdate(loss, eps=0.995)
    opt = torch.optim.Adam(loss.parameters(), 3e-4)
    success = torch.rand(b, 1) < 0.3
    td = TensorDict(
        {
            "pixels": frames(size, b),
            "goal_pixels": frames(size, b),
            "action": torch.rand(b, 4) * 2 - 1,
            ("next", "pixels"): frames(size, b),
            ("next", "goal_pixels"): frames(size, b),
            ("next", "reward"): success.float(),
            ("next", "success"): success,
            ("next", "terminated"): success,
            ("next", "done"): success,
        },
        [b],
    )
    critic = loss.qvalue_network.module

    def distance_update(cached: bool) -> None:
        critic.scores_action_candidates = cached
        out = loss(td)
        total = out["loss_qvalue"] + out["loss_cql"] + out["loss_actor"] + out["loss_alpha"]
        opt.zero_grad()
        total.backward()
        opt.step()

    if "distance" not in args.skip:
        before, after = side_by_side(
            lambda: distance_update(False), lambda: distance_update(True), args.repeats
        )
        row(f"distance update (batch {b}, CQL 10 actions)", before, after)
        # the twin critics batched by vmap (TorchRL's default) or called one after the other
        looped = GCDistanceLoss(
            make_gc_actor(GCImageActor(4, encoder=GCConvEncoder(size))),
            make_gc_qvalue(GCImageQValue(4, encoder=GCConvEncoder(size))),
            deactivate_vmap=True,
        )
        looped_opt = torch.optim.Adam(looped.parameters(), 3e-4)

        def looped_update() -> None:
            out = looped(td)
            total = out["loss_qvalue"] + out["loss_cql"] + out["loss_actor"] + out["loss_alpha"]
            looped_opt.zero_grad()
            total.backward()
            looped_opt.step()

        before, after = side_by_side(lambda: distance_update(True), looped_update, args.repeats)
        row("distance update, one encoding: critics vmapped -> looped", before, after)
    critic.scores_action_candidates = True

    if "layout" not in args.skip:
        encoder = critic.encoder
        pair = torch.cat([frames(size, 4 * b), frames(size, 4 * b)], -1)
        channels_last = pair.permute(0, 3, 1, 2).float().div(255.0)  # what the encoder does
        nchw = channels_last.contiguous()

        def encode(x: torch.Tensor) -> Callable[[], None]:
            def call() -> None:
                encoder.net(x).sum().backward()

            return call

        before, after = side_by_side(encode(nchw), encode(channels_last), args.repeats)
        row(f"conv encoder fwd + bwd ({4 * b} pairs): NCHW -> channels-last", before, after)

    if "compile" not in args.skip:  # torch.compile of the critic's encoder (its warm-up compiles)
        encoder = critic.encoder
        pair = torch.cat([frames(size, 4 * b), frames(size, 4 * b)], -1)
        x = pair.permute(0, 3, 1, 2).float().div(255.0)
        compiled = torch.compile(encoder.net)

        def encode_with(net: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], None]:
            def call() -> None:
                net(x).sum().backward()

            return call

        t0 = time.perf_counter()
        encode_with(compiled)()
        print(f"# torch.compile of the encoder: first call {time.perf_counter() - t0:.1f} s")
        before, after = side_by_side(encode_with(encoder.net), encode_with(compiled), args.repeats)
        row(f"conv encoder fwd + bwd ({4 * b} pairs): eager -> torch.compile", before, after)

    predictors = {
        cls: cls(4, image_size=size, filters=args.filters)
        for cls in (ConvActionConditionedPredictor, ConvLatentActionPredictor)
    }
    windows = TensorDict(
        observation=frames(size, 16, h + 1), action=torch.rand(16, h + 1, 4), batch_size=[16, h + 1]
    )

    def predictor_update(model: torch.nn.Module) -> Callable[[], None]:
        pred_loss = MultiStepPredictionLoss(model, horizon=h, error_scale=torch.tensor(255.0))
        popt = torch.optim.Adam(model.parameters(), 1e-3)

        def update() -> None:
            out = pred_loss(windows)
            popt.zero_grad()
            out["loss_prediction"].backward()
            popt.step()

        return update

    frame_model, latent_model = predictors.values()
    if "predictor" not in args.skip:
        before, after = side_by_side(
            predictor_update(frame_model), predictor_update(latent_model), args.repeats
        )
        row(f"predictor update (16 x {h + 1} frames)", before, after)
    if "compile" not in args.skip:  # the latent predictor's update, eager and compiled
        eager = ConvLatentActionPredictor(4, image_size=size, filters=args.filters)
        twin = copy.deepcopy(eager)
        compiled_update = predictor_update(torch.compile(twin))
        t0 = time.perf_counter()
        compiled_update()
        first = time.perf_counter() - t0
        print(f"# torch.compile of the latent predictor: first update {first:.1f} s")
        before, after = side_by_side(predictor_update(eager), compiled_update, args.repeats)
        row(f"latent predictor update (16 x {h + 1} frames): eager -> torch.compile", before, after)

    if "cem" not in args.skip:
        loss.eval()

        def distance(frame: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
            pair = TensorDict(pixels=frame, goal_pixels=goal, batch_size=frame.shape[:1])
            return loss.distance(pair)

        obs, goal = frames(size, args.envs), frames(size, args.envs)
        spec = Bounded(-1.0, 1.0, shape=(4,))
        kw = dict(num_candidates=args.candidates, num_elites=10, horizon=h, init_std=MBOLD_INIT_STD)
        planners = [
            GoalConditionedCEMPlanner(m.eval(), CallableCost(distance), spec, **kw)
            for m in (frame_model, latent_model)
        ]

        def decide(planner: GoalConditionedCEMPlanner) -> Callable[[], None]:
            def call() -> None:
                with torch.no_grad():
                    planner.plan(obs, goal)

            return call

        before, after = side_by_side(decide(planners[0]), decide(planners[1]), args.repeats)
        row(f"CEM decision ({args.candidates} x 3, {args.envs} env(s))", before, after)

    return 0


if __name__ == "__main__":
    sys.exit(main())
