"""Aggregate several seeds of ``examples/goplan/train.py`` into one table and one plot.

Each run dir holds ``results.csv`` and ``learning_curve.json`` (written by ``train.py``) and its
``checkpoint.pt`` with the per-episode results. The table gives, per method, the mean over seeds
of the per-seed average return with a 95% interval over seeds (normal approximation, ``1.96 std /
sqrt(seeds)``), the pooled success rate with its Wilson interval, and the per-seed returns::

    python examples/goplan/aggregate.py outputs/goplan_reach_s{0,1,2} --out outputs/goplan_reach

With ``--proposals`` it pools the runs' ``ablation_proposals.json`` (written by
``ablate_proposals.py``) instead: per proposal, the mean over seeds of the return alone and
inside the planner, with 95% intervals over seeds, into ``<out>/proposals.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from torchrl_goalplan.training import atomic_write_text, mean_confidence_interval, wilson_interval


def load_run(run_dir: Path) -> tuple[list[dict], list[dict]]:
    """``(rows of results.csv, learning-curve points)`` of one run dir."""
    with open(run_dir / "results.csv") as f:
        rows = list(csv.DictReader(f))
    curve_path = run_dir / "learning_curve.json"
    curve = json.loads(curve_path.read_text()) if curve_path.exists() else []
    return rows, curve


def aggregate(run_dirs: list[Path]) -> tuple[str, dict[str, dict]]:
    """Markdown table and per-method summary over the given run dirs (one seed each)."""
    per_method: dict[str, dict] = {}
    for run_dir in run_dirs:
        rows, _ = load_run(run_dir)
        for r in rows:
            m = per_method.setdefault(r["method"], {"returns": [], "succ": 0, "n": 0})
            n = int(r["episodes"])
            m["returns"].append(float(r["return_mean"]))
            m["succ"] += round(float(r["success_mean"]) * n)
            m["n"] += n
    lines = [
        f"{len(run_dirs)} seeds: " + ", ".join(str(d) for d in run_dirs),
        "",
        "| method | seeds x episodes | return (max 50), mean over seeds | 95% CI over seeds "
        "| final success (pooled) | 95% CI (Wilson) | per-seed returns |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, m in per_method.items():
        mean, lo, hi = mean_confidence_interval(m["returns"])
        s_lo, s_hi = wilson_interval(m["succ"], m["n"])
        m.update(mean=mean, low=lo, high=hi, success=m["succ"] / m["n"])
        per_seed = ", ".join(f"{x:.2f}" for x in m["returns"])
        lines.append(
            f"| {method} | {len(m['returns'])} x {m['n'] // len(m['returns'])} | {mean:.2f} "
            f"| [{lo:.2f}, {hi:.2f}] | {m['success']:.2f} | [{s_lo:.2f}, {s_hi:.2f}] "
            f"| {per_seed} |"
        )
    return "\n".join(lines) + "\n", per_method


def aggregate_proposals(run_dirs: list[Path]) -> str:
    """Markdown table of the proposal ablation over the given run dirs (one seed each)."""
    per: dict[str, dict[str, list[float]]] = {}
    for run_dir in run_dirs:
        results = json.loads((run_dir / "ablation_proposals.json").read_text())
        for name, res in results.items():
            entry = per.setdefault(name, {"alone": [], "planner": []})
            for part in ("alone", "planner"):
                returns = res[part]["returns"]
                entry[part].append(sum(returns) / len(returns))
    lines = [
        f"{len(run_dirs)} seeds: " + ", ".join(str(d) for d in run_dirs),
        "",
        "| proposal | alone: return, mean over seeds [95% CI] | planner: return, mean over seeds "
        "[95% CI] | planner, per seed |",
        "|---|---|---|---|",
    ]
    for name, entry in per.items():
        cells = []
        for part in ("alone", "planner"):
            mean, lo, hi = mean_confidence_interval(entry[part])
            cells.append(f"{mean:.2f} [{lo:.2f}, {hi:.2f}]")
        per_seed = ", ".join(f"{x:.2f}" for x in entry["planner"])
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | {per_seed} |")
    return "\n".join(lines) + "\n"


def plot(run_dirs: list[Path], summary: dict[str, dict], path: Path) -> None:
    """Learning curves of every seed plus the baselines' mean over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for i, run_dir in enumerate(run_dirs):
        _, curve = load_run(run_dir)
        if curve:
            pts = sorted(curve, key=lambda p: p["round"])
            ax.plot(
                [p["round"] for p in pts],
                [p["return"] for p in pts],
                "o-",
                color="C0",
                alpha=0.5 + 0.5 / len(run_dirs),
                label="GOPlan policy (per seed)" if i == 0 else None,
            )
    for method, color in (("GCSL", "C1"), ("WGCSL", "C2"), ("GOPlan2", "C3")):
        if method in summary:
            ax.axhline(summary[method]["mean"], ls="--", color=color, label=f"{method} (mean)")
    ax.set_xlabel("finetuning round (0 = pretrained prior)")
    ax.set_ylabel("return (max 50)")
    ax.set_ylim(0, 50)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> str:
    """Command line: run dirs, ``--out`` folder; prints and writes the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="folder for summary.md / .png")
    parser.add_argument(
        "--proposals", action="store_true", help="pool ablation_proposals.json instead"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.proposals:
        table = aggregate_proposals(args.run_dirs)
        atomic_write_text(table, args.out / "proposals.md")
        print(table)
        return table
    table, summary = aggregate(args.run_dirs)
    atomic_write_text(table, args.out / "summary.md")
    plot(args.run_dirs, summary, args.out / "learning_curves.png")
    print(table)
    return table


if __name__ == "__main__":
    main()
