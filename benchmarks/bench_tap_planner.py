"""Speed of TAP's latent beam search: uncached (re-decode prefixes) vs key/value-cached decoding.

Models at the original code's sizes (4 layers, 4 heads, embedding 128, K = 512 codes of
dimension 512, latent step 3, 24-step chunks), Hopper's dimensions (11-d states, 3-d actions),
random weights (the speed does not depend on them). Planning at the original setting: beam 64,
expansion 4, horizon 15 steps = 5 codes. Variants: the uncached search (re-decodes prefixes, as
the original code), the cached search in float32, under bfloat16 autocast, and on bfloat16 copies
of the models (weights stored in bfloat16: no casts per call). Variants are interleaved in one
run and the best of ``--repeats`` is kept (timings on a shared machine are fragile)::

    OMP_NUM_THREADS=2 python benchmarks/bench_tap_planner.py --threads 2

Prints a table of decisions per second (one decision = one call planning for every env) and the
cost of 16 envs relative to one env, with a "bare matmuls" row: the float32 matrix products of
the transformer blocks' linear layers alone (decoder: 3 new tokens per candidate per code step;
prior: 1), at the planner's shapes, timed the same way: the throughput bound of the machine.
The bfloat16 variants run only on CPUs with native bfloat16 matmuls (AVX512-BF16 / AMX; PyTorch
emulates them elsewhere, ~35x slower than float32) unless ``--bf16`` forces them.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

import torch

from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.planners.common import cpu_has_native_bfloat16
from torchrl_goalplan.planners.latent_beam import LatentBeamPlanner


def bare_matmuls(
    n_env: int, beam: int, expansion: int, codes: int, layers: int, embed: int, step: int
):
    """A closure doing the float32 matmuls of one decision's transformer blocks, nothing else."""
    rows = n_env * beam * expansion
    shapes = [(3 * embed, embed), (embed, embed), (4 * embed, embed), (embed, 4 * embed)]
    weights = [torch.randn(o, i) for o, i in shapes]
    xs = {m: {i: torch.randn(m, i) for i in (embed, 4 * embed)} for m in (rows * step, rows)}

    def run() -> None:
        for _ in range(codes):
            for m in (rows * step, rows):  # decoder (L tokens per candidate), prior (1 token)
                for _ in range(layers):
                    for w in weights:
                        torch.mm(xs[m][w.shape[1]], w.t())

    return run


def main(argv: list[str] | None = None) -> int:
    """Runs the benchmark and prints the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--old-repeats", type=int, default=2, help="repeats of the slow variant")
    parser.add_argument("--skip-old-above", type=int, default=16, help="old variant up to N envs")
    parser.add_argument("--bf16", action="store_true", help="run the bfloat16 variants anyway")
    parser.add_argument(
        "--smoke", action="store_true", help="tiny: 1 env, 1 repeat (the paper-size models)"
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.envs, args.repeats, args.old_repeats = [1], 1, 1
    native_bf16 = cpu_has_native_bfloat16()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the trainers: denormal floats are ~100x slower on CPU
    torch.manual_seed(0)
    obs_dim, act_dim = 11, 3
    vqvae = TrajectoryVQVAE(obs_dim, act_dim).eval()
    prior = LatentPrior(obs_dim, 512, max_codes=vqvae.num_latents).eval()
    variants = {
        "old (uncached)": dict(use_cache=False),
        "cached fp32": dict(use_cache=True),
    }
    bf16 = native_bf16 or args.bf16
    if bf16:
        variants["cached bf16"] = dict(use_cache=True, autocast_dtype=torch.bfloat16)
    planners = {
        name: LatentBeamPlanner(vqvae, prior, horizon=15, beam_width=64, expansion=4, **kw)
        for name, kw in variants.items()
    }
    if bf16:  # bfloat16 copies of the models: no per-call weight casts, AMX matmuls
        planners["cached bf16 weights"] = LatentBeamPlanner(
            copy.deepcopy(vqvae).to(torch.bfloat16),
            copy.deepcopy(prior).to(torch.bfloat16),
            horizon=15,
            beam_width=64,
            expansion=4,
        )
    best: dict[tuple[str, int], float] = {}
    for n_env in args.envs:
        obs = torch.randn(n_env, obs_dim)
        bound = bare_matmuls(n_env, 64, 4, 5, 4, vqvae.embed_dim, vqvae.latent_step)
        bound()  # warm-up
        for p in planners.values():
            if p.use_cache or n_env <= args.skip_old_above:
                p.plan(obs)
        for r in range(args.repeats):
            for name, p in planners.items():
                if not p.use_cache and (r >= args.old_repeats or n_env > args.skip_old_above):
                    continue
                t0 = time.perf_counter()
                p.plan(obs)
                dt = time.perf_counter() - t0
                best[name, n_env] = min(best.get((name, n_env), float("inf")), dt)
            t0 = time.perf_counter()
            bound()
            dt = time.perf_counter() - t0
            best["bare matmuls", n_env] = min(best.get(("bare matmuls", n_env), float("inf")), dt)
    load = os.getloadavg()
    print(
        f"threads={args.threads} load average={load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
        f"CPU capability {torch.backends.cpu.get_cpu_capability()}, native bfloat16 "
        f"{native_bf16}{'' if bf16 else ' (bfloat16 variants skipped; --bf16 forces them)'}"
    )
    print("| variant | envs | best s / decision | decisions / s | vs 1 env |")
    print("|---|---|---|---|---|")
    for name in [*planners, "bare matmuls"]:
        for n_env in args.envs:
            if (name, n_env) not in best:
                continue
            dt = best[name, n_env]
            rel = dt / best[name, args.envs[0]] if (name, args.envs[0]) in best else float("nan")
            print(f"| {name} | {n_env} | {dt:.4f} | {1.0 / dt:.1f} | {rel:.1f}x |")
    for n_env in args.envs:
        if ("old (uncached)", n_env) in best:
            old = best["old (uncached)", n_env]
            ups = ", ".join(
                f"{name} {old / best[name, n_env]:.1f}x"
                for name in planners
                if name.startswith("cached") and (name, n_env) in best
            )
            print(f"speed-up vs old at {n_env} envs: {ups}")
        bound = best["bare matmuls", n_env]
        print(
            f"{n_env} envs: cached fp32 takes {best['cached fp32', n_env] / bound:.1f}x "
            f"the bare float32 matmuls ({1.0 / bound:.1f} decisions/s at most)"
        )

    return 0


if __name__ == "__main__":
    sys.exit(main())
