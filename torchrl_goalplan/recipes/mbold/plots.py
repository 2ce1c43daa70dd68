"""MBOLD's figure-6 heatmaps: the distances over a grid of positions around a goal."""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["save_heatmaps"]


def save_heatmaps(
    maps: dict[str, torch.Tensor],
    xs: torch.Tensor,
    ys: torch.Tensor,
    goal: torch.Tensor,
    what: str,
    path: Path,
) -> None:
    """Writes MBOLD's figure-6 panels to ``path.png`` and the maps to ``path.pt``.

    Args:
        maps: panel name -> ``(len(ys), len(xs))`` map (rows: y); names starting with
            ``"learned"`` are drawn on a log scale.
        xs: the grid's x coordinates.
        ys: the grid's y coordinates.
        goal: the goal (its first two coordinates are starred).
        what: what moves over the grid (``"hand"``, ``"object"``), for the axis labels.
        path: the files' path without suffix.
    """
    # local: start-up time (pyplot loads only when a heatmap is drawn), and the Agg backend
    # must be chosen before pyplot is imported
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    torch.save({"x": xs, "y": ys, "maps": maps, "goal": goal}, path.with_suffix(".pt"))
    fig, axes = plt.subplots(1, len(maps), figsize=(4.2 * len(maps), 3.6), squeeze=False)
    for ax, (name, dist) in zip(axes[0], maps.items(), strict=True):
        log = name.startswith("learned")
        im = ax.imshow(
            dist.clamp_min(1.0 if log else 0.0).numpy(), origin="lower", cmap="viridis",
            norm=matplotlib.colors.LogNorm() if log else None,
            extent=[float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])],
        )  # fmt: skip
        ax.plot(float(goal[0]), float(goal[1]), marker="*", color="red", markersize=12)
        ax.set_xlabel(f"{what} x (m)")
        ax.set_ylabel(f"{what} y (m)")
        ax.set_title(name + (" (log)" if log else ""), fontsize=9)
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)
