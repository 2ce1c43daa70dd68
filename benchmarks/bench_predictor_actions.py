"""Does MBOLD's image predictor learn what the actions do? Its variants side by side, one run.

The first ``mbold-images --preset cpu`` seed on ``reach-v3`` planned with a frame predictor
that ignored its actions (``docs/mbold.md``). This script trains
:class:`~torchrl_goalplan.modules.ConvLatentActionPredictor` variants from the same seed on the
same windows of a random reach dataset (``--dataset-root``; collected there if missing, as
the recipe collects it) and reports, every quarter of ``--updates``, on 8 fixed batches of
windows of that dataset:

* ``effect``: ``MultiStepPredictionLoss.action_sensitivity``'s ``action_effect_last``
  (:mod:`torchrl_goalplan.objectives.prediction`), the mean change (grey levels) of the last
  predicted frame when the window's actions are swapped for another window's; a model that
  ignores them gives 0;
* ``changed error``: the mean absolute error of the last frame on the pixels that moved since
  the first frame; copying the first frame gets ``copy`` there;
* ``static error``: the same on the pixels that did not move (a copy gets 0).

Variants (``--variants``, comma-separated; ``+`` joins settings): ``norm=0|1`` the bottleneck
normalisation, ``comp=mask|residual`` the compositing, ``w=<float>`` the change weight of
:class:`~torchrl_goalplan.objectives.prediction.MultiStepPredictionLoss`.

Run: ``python benchmarks/bench_predictor_actions.py --dataset-root data/reach_500 --updates 400``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from torchrl_goalplan.modules import ConvLatentActionPredictor
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss
from torchrl_goalplan.recipes.common import adam, load_or_collect

DEFAULT_VARIANTS = "norm=0,norm=1,norm=1+w=20,norm=1+comp=residual,norm=1+comp=residual+w=20"


def parse_variant(text: str) -> dict[str, str]:
    """``"norm=1+comp=residual+w=20"`` -> ``{"norm": "1", "comp": "residual", "w": "20"}``."""
    settings = dict(part.split("=", 1) for part in text.split("+"))
    unknown = set(settings) - {"norm", "comp", "w"}
    if unknown:
        raise SystemExit(f"unknown variant settings {sorted(unknown)} in {text!r}")
    return settings


@torch.no_grad()
def measure(loss: MultiStepPredictionLoss, batches: list) -> dict[str, float]:
    """Action effect and last-frame errors on changed / static pixels, means over batches."""
    model = loss.predictor_network
    out = {"effect": 0.0, "changed": 0.0, "copy": 0.0, "static": 0.0}
    for b in batches:
        out["effect"] += float(loss.action_sensitivity(b)["action_effect_last"])
        obs = b["pixels"].float()
        pred = model(b["pixels"][:, 0], b["action"][:, :-1], last_only=True)[:, 0]
        moved = (obs[:, -1] - obs[:, 0]).abs() > 0
        err = (pred.clamp(0, 255) - obs[:, -1]).abs()
        out["changed"] += float(err[moved].mean())
        out["copy"] += float((obs[:, 0] - obs[:, -1]).abs()[moved].mean())
        out["static"] += float(err[~moved].mean())
    return {k: v / len(batches) for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset-root", help="required unless --smoke")
    parser.add_argument("--episodes", type=int, default=500, help="collected if missing")
    parser.add_argument("--variants", default=DEFAULT_VARIANTS)
    parser.add_argument("--updates", type=int, default=400)
    parser.add_argument("--batch-size", type=int, default=8, help="windows per update")
    parser.add_argument("--horizon", type=int, default=13)
    parser.add_argument("--image-size", type=int, default=48)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: 2 collected episodes (in a temporary folder unless --dataset-root), "
        "2 updates of one variant",
    )
    args = parser.parse_args(argv)
    tmp = None
    if args.smoke:
        args.episodes, args.variants, args.updates, args.batch_size = 2, "norm=1", 2, 2
        args.horizon = 4
        if args.dataset_root is None:
            tmp = tempfile.TemporaryDirectory(prefix="bench_predictor_actions_")
            args.dataset_root = str(Path(tmp.name) / "reach")
    if args.dataset_root is None:
        parser.error("--dataset-root is required (unless --smoke)")
    variants = [(v, parse_variant(v)) for v in args.variants.split(",")]
    torch.set_num_threads(args.threads)
    data = load_or_collect(
        args.dataset_root, task="reach-v3", policy="correlated_noise",
        num_episodes=args.episodes, episode_steps=30, seed=0, from_pixels=True,
        image_size=args.image_size,
    )  # fmt: skip
    h = args.horizon
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]),
        sampler=SliceSampler(slice_len=h + 1, traj_key="episode", strict_length=True),
        batch_size=args.batch_size * (h + 1),
    )
    buffer.extend(data.select("pixels", "action", "episode"))
    torch.manual_seed(123)
    fixed = [buffer.sample().reshape(-1, h + 1) for _ in range(8)]
    print(f"# {data.shape[0]} transitions, {args.updates} updates of {args.batch_size} windows")
    print("| variant | updates | effect | changed error (copy) | static error | s/update |")
    print("|---|---|---|---|---|---|")
    for name, v in variants:
        torch.manual_seed(0)
        model = ConvLatentActionPredictor(
            data["action"].shape[-1], image_size=args.image_size, filters=(16, 32, 64),
            bottleneck_norm=v.get("norm", "1") == "1", composite=v.get("comp", "mask"),
        )  # fmt: skip
        loss = MultiStepPredictionLoss(
            model, horizon=h, error_scale=torch.tensor(255.0), change_weight=float(v.get("w", 0))
        )
        loss.set_keys(observation="pixels")
        opt = adam(model.parameters(), args.lr)
        torch.manual_seed(1)  # every variant sees the same windows
        spent, every = 0.0, max(args.updates // 4, 1)
        for i in range(1, args.updates + 1):
            t0 = time.perf_counter()
            out = loss(buffer.sample().reshape(-1, h + 1))
            opt.zero_grad(set_to_none=True)
            out["loss_prediction"].backward()
            opt.step()
            spent += time.perf_counter() - t0
            if i % every == 0 or i == args.updates:
                per = spent / i
                model.eval()
                m = measure(loss, fixed)
                model.train()
                print(
                    f"| {name} | {i} | {m['effect']:.3g} | {m['changed']:.2f} ({m['copy']:.2f}) "
                    f"| {m['static']:.2f} | {per:.2f} |",
                    flush=True,
                )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
