"""Why does MBOLD's conv actor trail CEM with the same critic? Measure what the critic ranks.

MBOLD's image results put CEM + the learned distance far above the Q-only policy, and an
``mbold-images --preset cpu`` run on ``reach-v3`` does too, but its conv TD3 actor and Q-only
random shooting reach far less than the paper's 31.8% (``docs/mbold.md``). Both act on how
``Q(s, a, g)`` ranks *actions* at one state, while CEM ranks the *states* its predictor
reaches. This script loads a run (:func:`~torchrl_goalplan.recipes.load_run`) and measures
both rankings on image pairs of the run's own dataset, by the true distance between the hand
(``reach``) or object positions of the state and of the goal frame:

* ``state rho``: Spearman correlation, over the pairs of a bin and over all pairs,
  between the learned distance ``d(s, g)`` (:meth:`GCDistanceLoss.distance`, what CEM
  ranks by) and the true distance;
* ``action gap``: ``max_a Q - min_a Q`` over ``--actions`` uniform actions at the same pair
  (twin-critic minimum, eval mode), against ``Q per cm``: how much the state value changes per
  centimetre of true distance in that bin (a least-squares slope). One step of Meta-World's
  mocap moves the hand about 1 cm, so an action ranking needs the action gap to resolve about
  ``Q per cm``;
* ``action rho`` (reach only): Spearman correlation, across the actions of a pair, between
  ``Q(s, a, g)`` and the action's progress towards the goal (``a[:3]`` projected on the
  hand-to-goal direction), mean over the pairs; 1 for a critic that ranks actions as the true
  one-step progress does, 0 for one that ignores them;
* ``cos actor`` / ``cos argmax`` (reach only): cosine between the hand-to-goal direction and
  ``a[:3]`` of the actor's action / of the best of the uniform actions;
* the run's heatmap (``distance_heatmap.pt``, test goal 0's scene with the hand or object
  moved over a grid): Spearman correlation of the learned distance with the true distance and
  with the x and y offsets from the goal apart, and the median learned distance near (< 3 cm)
  and far (> 8 cm) from the goal, and the pixel MSE's correlation with the true distance.

The goal frames are half later frames of the same episode (1 to 20 steps on), half frames
from anywhere in the dataset (mostly other episodes), so the bins from a few millimetres to
tens of centimetres are filled; the rows are split by whether the goal frame comes from the
state's episode (each episode's scene differs a little: the critic may tell them apart).

Run from the folder the run was trained from (its ``dataset_root`` may be relative)::

    python diagnostics/diagnose_image_critic.py outputs/mbi/reach_cpu2_s0 --pairs 1024
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_goalplan.recipes import load_run

BINS_CM = (0.0, 2.0, 4.0, 8.0, 15.0, float("inf"))


def spearman(x: torch.Tensor, y: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Spearman rank correlation of ``x`` and ``y`` along ``dim`` (ties broken by order)."""
    rx = x.argsort(dim).argsort(dim).double()
    ry = y.argsort(dim).argsort(dim).double()
    rx = rx - rx.mean(dim, keepdim=True)
    ry = ry - ry.mean(dim, keepdim=True)
    return (rx * ry).sum(dim) / (rx.square().sum(dim) * ry.square().sum(dim)).sqrt()


def sample_pairs(
    data: TensorDict, num: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """States, goal frames (half 1-20 steps later in the episode, half anywhere), same-episode."""
    n = data.shape[0]
    episode = data["episode"].reshape(-1)
    state = torch.randint(n, (num,), generator=generator)
    goal = torch.randint(n, (num,), generator=generator)  # other frames (mostly other episodes)
    half = num // 2
    offset = torch.randint(1, 21, (half,), generator=generator)
    later = (state[:half] + offset).clamp(max=n - 1)
    same = episode[later] == episode[state[:half]]
    goal[:half] = torch.where(same, later, state[:half])  # past the episode's end: the state
    return state, goal, episode[state] == episode[goal]


@torch.no_grad()
def diagnose(
    run_dir: str, num_pairs: int, num_actions: int, seed: int, batch: int, step: int | None = None
) -> str:
    """The table of the module docstring for the run in ``run_dir`` (its kept ``step``)."""
    recipe = load_run(run_dir, step)
    loss = recipe.distance_loss.eval()
    data = recipe.distance_rb.storage[: len(recipe.distance_rb.storage)]
    reach = recipe.cfg.task.startswith("reach")
    gen = torch.Generator().manual_seed(seed)
    state, goal, same_episode = sample_pairs(data, num_pairs, gen)
    where = data["achieved_goal"].double()
    true_cm = 100.0 * (where[state] - where[goal]).norm(dim=-1)
    hand = data["proprio"][:, :3].double() if "proprio" in data.keys() else where
    to_goal = where[goal] - hand[state]
    direction = to_goal / to_goal.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    actions = torch.rand(num_pairs, num_actions, 4, generator=gen) * 2 - 1
    dist, value, qs, actor_action = [], [], [], []
    for lo in range(0, num_pairs, batch):
        sl = slice(lo, lo + batch)
        td = TensorDict(
            {"pixels": data["pixels"][state[sl]], "goal_pixels": data["pixels"][goal[sl]]},
            batch_size=[len(state[sl])],
        )
        dist.append(loss.distance(td))
        value.append(loss.state_value(td))
        qs.append(loss.action_value(td.clone(False).set("action", actions[sl])))  # (b, K)
        with loss.actor_network_params.to_module(loss.actor_network):
            actor_action.append(loss.actor_network(td.clone())["action"])
    dist, value = torch.cat(dist).double(), torch.cat(value).double()
    qs, actor_action = torch.cat(qs).double(), torch.cat(actor_action).double()
    gap = qs.max(-1).values - qs.min(-1).values
    progress = (actions[..., :3].double() * direction.unsqueeze(1)).sum(-1)
    action_rho = spearman(qs, progress)
    best = actions[torch.arange(num_pairs), qs.argmax(-1), :3].double()
    cos_best = torch.nn.functional.cosine_similarity(best, direction, dim=-1)
    cos_actor = torch.nn.functional.cosine_similarity(actor_action[:, :3], direction, dim=-1)

    lines = [
        f"run {run_dir} (step {recipe.step}, task {recipe.cfg.task}): {num_pairs} pairs, "
        f"{num_actions} uniform actions each",
        f"all pairs: state rho {float(spearman(dist, true_cm)):.3f}, state value "
        f"{float(value.mean()):.3f} +- {float(value.std()):.3f} (mean +- std over the pairs)",
        "| goal frame | true distance (cm) | pairs | state rho | Q (mean) | Q per cm | action gap |"
        + (" action rho | cos actor | cos argmax |" if reach else ""),
        "|---|---|---|---|---|---|---|" + ("---|---|---|" if reach else ""),
    ]
    groups = {"same episode": same_episode, "other episode": ~same_episode}
    bins = list(zip(BINS_CM[:-1], BINS_CM[1:], strict=True))
    for (name, group), (lo, hi) in itertools.product(groups.items(), bins):
        m = group & (true_cm >= lo) & (true_cm < hi)
        if m.sum() < 3:
            continue
        x, y = true_cm[m], value[m]
        slope = ((x - x.mean()) * (y - y.mean())).sum() / (x - x.mean()).square().sum()
        row = (
            f"| {name} | {lo:g}-{hi:g} | {int(m.sum())} | {float(spearman(dist[m], x)):.3f} | "
            f"{float(y.mean()):.3f} | {float(-slope):.4f} | {float(gap[m].mean()):.4f} |"
        )
        if reach:
            row += (
                f" {float(action_rho[m].nanmean()):.3f} | {float(cos_actor[m].mean()):.3f} |"
                f" {float(cos_best[m].mean()):.3f} |"
            )
        lines.append(row)
    lines.append(heatmap_summary(Path(run_dir) / "distance_heatmap.pt"))
    return "\n".join(lines)


def heatmap_summary(path: Path) -> str:
    """Rank agreement of a run's heatmap (``distance_heatmap.pt``) with the true distance."""
    if not path.is_file():
        return f"(no {path}: the run was evaluated without its heatmap)"
    saved = torch.load(path)
    maps = saved["maps"]
    learned = next(v for k, v in maps.items() if k.startswith("learned")).double()
    true_cm = maps["true distance (cm)"].reshape(-1).double()
    dy, dx = torch.meshgrid(
        (saved["y"] - saved["goal"][1]).abs(), (saved["x"] - saved["goal"][0]).abs(), indexing="ij"
    )  # rows: y, columns: x, as the maps
    learned = learned.reshape(-1)
    near, far = learned[true_cm < 3.0], learned[true_cm > 8.0]
    mse = maps.get("pixel MSE to the goal image")  # heatmaps written since 2026-12-21
    mse_text = (
        ""
        if mse is None
        else (f"; pixel MSE: rho {float(spearman(mse.reshape(-1).double(), true_cm)):.3f}")
    )
    return (
        f"heatmap ({path}): rho with the true distance {float(spearman(learned, true_cm)):.3f}, "
        f"with |x - x_goal| {float(spearman(learned, dx.reshape(-1).double())):.3f}, "
        f"with |y - y_goal| {float(spearman(learned, dy.reshape(-1).double())):.3f}; "
        f"median learned distance {float(near.median()):.2f} within 3 cm ({len(near)} points), "
        f"{float(far.median()):.2f} beyond 8 cm ({len(far)} points)" + mse_text
    )


def main() -> None:
    """Print the diagnosis table of each run given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", help="mbold-images run folders")
    parser.add_argument("--pairs", type=int, default=1024, help="image pairs (state, goal frame)")
    parser.add_argument("--actions", type=int, default=64, help="uniform actions per pair")
    parser.add_argument("--batch", type=int, default=128, help="pairs per critic call")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pairs and actions")
    parser.add_argument("--num-threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--step", type=int, default=None, help="a kept checkpoint's step")
    args = parser.parse_args()
    torch.set_num_threads(args.num_threads)
    for run_dir in args.run_dirs:
        start = time.perf_counter()
        print(diagnose(run_dir, args.pairs, args.actions, args.seed, args.batch, args.step))
        print(f"({time.perf_counter() - start:.1f} s)\n")


if __name__ == "__main__":
    main()
