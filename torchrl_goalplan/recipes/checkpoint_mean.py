"""OGBench's report of a run: the mean over its last kept checkpoints.

OGBench reports each agent's success as the mean over its last three evaluations. ``eval RUN
--last K`` evaluates each of the ``K`` newest kept checkpoints through the engine's one runner
(:mod:`~torchrl_goalplan.recipes.evaluation`), and :func:`mean_over_checkpoints` combines their
rows per method.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torchrl_goalplan.training import wilson_interval

__all__ = ["mean_over_checkpoints", "mean_over_checkpoints_table"]


def mean_over_checkpoints(
    per_step: Sequence[tuple[int, Sequence[Mapping[str, Any]]]],
) -> list[dict[str, Any]]:
    """Per method, the evaluations of several checkpoints and their mean (OGBench's last 3).

    OGBench reports the mean over its last three evaluations; here each of the checkpoints is
    evaluated on the same test goals and the rows are combined per method: the successes pooled
    over all their episodes (with the Wilson 95% interval of the pooled count), the mean of the
    per-checkpoint rates, the goal reached at any step and the per-task counts pooled the same
    way where the rows have them, and the mean of the mean returns.

    Args:
        per_step: ``(step, rows)`` per checkpoint, rows as :func:`success_row` makes them
            (``method``, ``successes``, ``episodes``, ``success_rate``; a row without
            ``successes`` contributes its ``mean_return`` only).

    Returns:
        One row per method, in the first checkpoint's order: ``method``, ``steps``,
        ``per_checkpoint`` (``step``, ``successes``, ``episodes``, ``success_rate``,
        ``ci95_low``, ``ci95_high``, and ``reached`` / ``mean_final_distance`` /
        ``mean_return`` / ``per_task`` where present), the pooled
        ``successes`` / ``episodes`` / ``success_rate`` / ``ci95_low`` / ``ci95_high``,
        ``mean_success_rate``, ``reached``, ``per_task`` and ``mean_return``.

    Raises:
        ValueError: if ``per_step`` is empty, or the checkpoints' rows name different methods.

    Examples:
        >>> rows = lambda k: [{"method": "gcbc", "successes": k, "episodes": 10,
        ...                    "success_rate": k / 10, "mean_return": float(k)}]
        >>> out = mean_over_checkpoints([(1000, rows(2)), (2000, rows(5))])
        >>> out[0]["successes"], out[0]["episodes"], out[0]["mean_success_rate"]
        (7, 20, 0.35)
    """
    if not per_step:
        raise ValueError("mean_over_checkpoints needs at least one checkpoint's rows")
    methods = [r["method"] for r in per_step[0][1]]
    for step, rows in per_step:
        if [r["method"] for r in rows] != methods:
            raise ValueError(
                f"the checkpoint of step {step} has the methods {[r['method'] for r in rows]}, "
                f"the checkpoint of step {per_step[0][0]} {methods}"
            )
    out = []
    for i, method in enumerate(methods):
        rows = [(step, rows[i]) for step, rows in per_step]
        row: dict[str, Any] = {"method": method, "steps": [step for step, _ in rows]}
        returns = [r["mean_return"] for _, r in rows if "mean_return" in r]
        if all("successes" in r for _, r in rows):
            keys = (
                "successes", "episodes", "success_rate", "ci95_low", "ci95_high", "reached",
                "mean_final_distance", "mean_return",
            )  # fmt: skip
            row["per_checkpoint"] = [
                {"step": step, **{k: r[k] for k in keys if k in r},
                 **({"per_task": r["per_task"]} if "per_task" in r else {})}
                for step, r in rows
            ]  # fmt: skip
            succ = sum(int(r["successes"]) for _, r in rows)
            n = sum(int(r["episodes"]) for _, r in rows)
            lo, hi = wilson_interval(succ, n)
            row.update(
                successes=succ,
                episodes=n,
                success_rate=succ / max(n, 1),
                ci95_low=lo,
                ci95_high=hi,
                mean_success_rate=sum(r["success_rate"] for _, r in rows) / len(rows),
            )
            if all("reached" in r for _, r in rows):
                row["reached"] = sum(int(r["reached"]) for _, r in rows)
            if all("per_task" in r for _, r in rows):
                tasks: dict[str, list[int]] = {}
                for _, r in rows:
                    for task, (s, m) in r["per_task"].items():
                        pooled = tasks.setdefault(task, [0, 0])
                        pooled[0], pooled[1] = pooled[0] + int(s), pooled[1] + int(m)
                row["per_task"] = tasks
        else:
            row["per_checkpoint"] = [
                {"step": step, "mean_return": r.get("mean_return")} for step, r in rows
            ]
        if len(returns) == len(rows):
            row["mean_return"] = sum(returns) / len(returns)
        out.append(row)
    return out


def mean_over_checkpoints_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """:func:`mean_over_checkpoints`' rows as a markdown table (rates in %).

    Args:
        rows: the combined rows.

    Returns:
        The table: a column per checkpoint (``successes/episodes``), the mean of the rates,
        the pooled successes with their Wilson 95% interval, and the pooled per-task counts
        where the rows have them.
    """
    steps = rows[0]["steps"] if rows else []
    per_task = any("per_task" in r for r in rows)
    head = "".join(f" step {s} |" for s in steps)
    lines = [
        f"| method |{head} mean of rates | pooled success [Wilson 95%] | mean return |"
        + (" per task (pooled) |" if per_task else ""),
        "|---|" + "---|" * len(steps) + "---|---|---|" + ("---|" if per_task else ""),
    ]
    for r in rows:
        ret = "-" if r.get("mean_return") is None else f"{r['mean_return']:.2f}"
        if "successes" not in r:
            cells = "".join(f" {c['mean_return']:.2f} |" for c in r["per_checkpoint"])
            lines.append(f"| {r['method']} |{cells} - | - | {ret} |" + (" - |" if per_task else ""))
            continue
        cells = "".join(
            f" {100 * c['success_rate']:.1f}% ({c['successes']}/{c['episodes']}) |"
            for c in r["per_checkpoint"]
        )
        pooled = (
            f"{100 * r['success_rate']:.1f}% ({r['successes']}/{r['episodes']}) "
            f"[{100 * r['ci95_low']:.1f}, {100 * r['ci95_high']:.1f}]"
        )
        tasks = r.get("per_task", {})
        task_cell = f" {', '.join(f'{s}/{n}' for s, n in tasks.values()) or '-'} |"
        lines.append(
            f"| {r['method']} |{cells} {100 * r['mean_success_rate']:.1f}% | {pooled} | {ret} |"
            + (task_cell if per_task else "")
        )
    return "\n".join(lines)
