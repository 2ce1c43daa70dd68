r"""Aggregate ``results.csv`` of several ``examples/tap/train.py`` runs (one per seed).

For every method, the mean over runs of the per-run mean return, the 95% interval over runs
(normal approximation, ``mean_confidence_interval``) and the per-run means::

    python examples/tap/aggregate.py outputs/tap_hopper_s0 outputs/tap_hopper_s1 \
        outputs/tap_hopper_s2 --out outputs/tap_hopper_seeds.md
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from torchrl_goalplan.training import atomic_write_text, mean_confidence_interval


def aggregate(run_dirs: list[Path]) -> str:
    """Markdown table over runs; methods in first-seen order."""
    per_method: dict[str, list[float]] = {}
    for run in run_dirs:
        with open(Path(run) / "results.csv") as f:
            for row in csv.DictReader(f):
                per_method.setdefault(row["method"], []).append(float(row["return_mean"]))
    lines = [
        f"{len(run_dirs)} runs: {', '.join(str(r) for r in run_dirs)}",
        "",
        "| method | runs | mean return over runs | 95% CI over runs | per-run means |",
        "|---|---|---|---|---|",
    ]
    for method, values in per_method.items():
        mean, lo, hi = mean_confidence_interval(values)
        runs = ", ".join(f"{v:.1f}" for v in values)
        lines.append(f"| {method} | {len(values)} | {mean:.1f} | [{lo:.1f}, {hi:.1f}] | {runs} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> str:
    """Command line: run folders, optional ``--out`` markdown file."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    table = aggregate(args.runs)
    if args.out is not None:
        atomic_write_text(table, args.out)
    print(table)
    return table


if __name__ == "__main__":
    main()
