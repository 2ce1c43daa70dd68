"""Speed of one planning rollout of ``ResidualStatePredictor``: step by step, folded, bare matmuls.

Setting (the CEM planner's at MBOLD's defaults): ``N = 200`` candidates, horizon ``h = 13``,
the 36-d Meta-World state with the 18 velocity (difference) features, 4-d actions, 256 x 256.
Compared in one run, interleaved, on the same fitted network:

* ``step``: ``h`` calls of :meth:`ResidualStatePredictor.step` (standardise, difference
  features, ``cat``, MLP, output scale, residual sum: ~14 kernels per step), the path training
  takes;
* ``folded``: ``model(obs, actions)`` under ``torch.no_grad()``, the path planners take, where
  the affine pieces are folded into the first and last layers' weights;
* ``bare``: the three ``x @ W.T`` products per step alone, at the same shapes (the bound).

Each row is printed for float32 and, where the CPU has native bfloat16 matmuls (or with
``--bf16``), under bfloat16 autocast.

Run: ``python benchmarks/bench_state_predictor.py [--threads 1] [--repeats 30] [--bf16]``.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from torchrl_goalplan.modules import ResidualStatePredictor
from torchrl_goalplan.planners.common import cpu_has_native_bfloat16


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=13)
    parser.add_argument("--bf16", action="store_true", help="time bfloat16 even where emulated")
    parser.add_argument(
        "--smoke", action="store_true", help="tiny: 20 candidates, h = 3, 2 repeats"
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.repeats, args.candidates, args.horizon = 2, 20, 3
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n, h, d, a = args.candidates, args.horizon, 36, 4
    model = ResidualStatePredictor(d, a, difference_indices=(range(18), range(18, 36)))
    torch.nn.init.normal_(model.net[-1].weight, std=0.01)
    model.fit_normalization(torch.randn(1000, d), torch.randn(1000, d))
    obs, actions = torch.randn(n, d), torch.rand(n, h, a) * 2 - 1
    weights = [m.weight.detach() for m in model.net if isinstance(m, torch.nn.Linear)]
    x0 = torch.randn(n, weights[0].shape[1])

    def step() -> torch.Tensor:
        state, preds = obs, []
        for k in range(h):
            state = model.step(state, actions[:, k])
            preds.append(state)
        return torch.stack(preds, 1)

    def folded() -> torch.Tensor:
        return model(obs, actions)

    def bare() -> torch.Tensor:
        for _ in range(h):
            y = torch.relu(x0 @ weights[0].t())
            y = torch.relu(y @ weights[1].t())
            y = y @ weights[2].t()
        return y

    variants = {"step": step, "folded": folded, "bare": bare}
    dtypes = [False] + ([True] if args.bf16 or cpu_has_native_bfloat16() else [])
    print(f"torch {torch.__version__}, threads {args.threads}, N={n}, h={h}, obs {d}, 256x256")
    print("| autocast | variant | ms / rollout | vs bare |")
    print("|---|---|---|---|")
    with torch.no_grad():
        err = (step() - folded()).abs().max().item()
        for bf16 in dtypes:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                times: dict[str, list[float]] = {k: [] for k in variants}
                for _ in range(args.repeats):
                    for name, fn in variants.items():
                        t0 = time.perf_counter()
                        fn()
                        times[name].append(time.perf_counter() - t0)
            med = {k: sorted(v)[len(v) // 2] * 1e3 for k, v in times.items()}
            for name in variants:
                label = "bf16" if bf16 else "fp32"
                print(f"| {label} | {name} | {med[name]:.2f} | {med[name] / med['bare']:.2f}x |")
    print(f"max |step - folded| in float32: {err:.2e}")

    return 0


if __name__ == "__main__":
    sys.exit(main())
