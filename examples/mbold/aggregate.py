r"""Pools the ``results.csv`` of several seeds of ``train.py`` into one table and plot.

For each method: the success rate of every seed, the pooled rate over all test episodes with its
95% Wilson interval, and the mean over seeds with a normal 95% interval. A run dir may hold
extra ``results_*.csv`` files (e.g. methods evaluated in a later invocation); all are read, the
newest row of a method wins.

Usage::

    python examples/mbold/aggregate.py outputs/mbold_reach_s0 outputs/mbold_reach_s1 \\
        outputs/mbold_reach_s2 --out outputs/mbold_reach_summary
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from train import plot_results

from torchrl_goalplan.training import mean_confidence_interval, wilson_interval


def read_run(run_dir: Path) -> dict[str, dict]:
    """``{method: row}`` of one run dir (results*.csv, oldest first, later files override)."""
    rows: dict[str, dict] = {}
    files = sorted(run_dir.glob("results*.csv"), key=lambda p: p.stat().st_mtime)
    for f in files:
        for r in csv.DictReader(open(f)):
            rows[r["method"]] = r
    return rows


def aggregate(run_dirs: list[Path]) -> list[dict]:
    """One row per method with per-seed, pooled and mean-over-seeds success rates."""
    runs = [read_run(d) for d in run_dirs]
    methods: list[str] = []
    for r in runs:
        methods += [m for m in r if m not in methods]
    out = []
    for m in methods:
        per = [r[m] for r in runs if m in r]
        succ = sum(int(p["successes"]) for p in per)
        n = sum(int(p["episodes"]) for p in per)
        lo, hi = wilson_interval(succ, n)
        rates = [float(p["success_rate"]) for p in per]
        mean, mlo, mhi = mean_confidence_interval(rates)
        mlo, mhi = max(0.0, mlo), min(1.0, mhi)  # a rate: clip the normal interval to [0, 1]
        out.append(
            {
                "method": m,
                "seeds": len(per),
                "per_seed": " / ".join(f"{p['successes']}/{p['episodes']}" for p in per),
                "successes": succ,
                "episodes": n,
                "success_rate": succ / max(n, 1),
                "ci95_low": lo,
                "ci95_high": hi,
                "seed_mean": mean,
                "seed_ci95_low": mlo,
                "seed_ci95_high": mhi,
            }
        )
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    """Writes summary.md / summary.csv / summary.png into ``--out``."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    rows = aggregate(args.run_dirs)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"runs: {', '.join(str(d) for d in args.run_dirs)}",
        "",
        "| method | seeds | per seed | pooled | 95% CI (Wilson, pooled) | mean over seeds "
        "(95% CI) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['seeds']} | {r['per_seed']} | {r['successes']}/{r['episodes']} "
            f"= {r['success_rate']:.1%} | [{r['ci95_low']:.1%}, {r['ci95_high']:.1%}] | "
            f"{r['seed_mean']:.1%} [{r['seed_ci95_low']:.1%}, {r['seed_ci95_high']:.1%}] |"
        )
    table = "\n".join(lines) + "\n"
    (args.out / "summary.md").write_text(table)
    plot_results(rows, args.out / "summary.png", args.title or "pooled over seeds")
    print(table)
    return rows


if __name__ == "__main__":
    main()
