r"""Training throughput (updates/s) of the MBOLD and GOPlan recipes against their floors.

For each recipe, at unchanged settings (same networks, batch and data), one run times:

1. ``recipe, ...``: the engine's update (``torchrl-goalplan train mbold / goplan``),
   ``MBOLDRecipe`` at its defaults and ``GOPlanRecipe`` in its pretraining phase at
   ``--preset quick``: ``loss modules`` (``impl: modules``, the reference: the TorchRL loss
   modules of ``torchrl_goalplan.objectives``, replay-buffer sampling, Adam, the target
   update), ``fused (default)`` the recipes' default fused step
   (``torchrl_goalplan.recipes.fused``: the same losses as plain tensor code on the loss
   modules' own parameters), ``fused + compile`` (MBOLD) the same with its losses in
   ``torch.compile``. All use fused Adam and sample from the TorchRL replay buffers.
2. ``plain torch``: the same update in plain tensors (no TensorDict, no loss module, no replay
   buffer: index sampling on flat tensors), the same math at the same shapes (twin critics and
   the dynamics ensemble as stacked weights and batched matmuls, as TorchRL's ``vmap`` and
   ``EnsembleLinear`` do). ``--check`` verifies that it computes the recipe's losses.
3. ``matmul bound``: only the matmuls of the nn.Linear layers of that update, recorded from one
   plain-torch update (shapes, and whether the weight and the input need gradients), replayed
   as ``mm`` / ``bmm`` into preallocated outputs: forward, and for backward ``dX = dY @ W^T``
   and ``dW = X^T @ dY`` where autograd computes them (about 3x the forward FLOPs).

This script reads no code from git: the former example trainers' loops (``today`` in the
tables of ``docs/benchmarks.md`` up to 2026-12-17) are frozen measurements there, of code that
no longer exists.

Variants are callables ``fn(n)`` running ``n`` updates, kept in a dict per recipe
(``recipe.variants`` in ``build_mbold`` / ``build_goplan``): another variant is one more
entry. They are timed interleaved (every repeat runs each variant once, in turn), best of
``--repeats``, after ``--warmup`` untimed updates. Table columns: ``x loss modules`` = the
loss-modules update's time / the variant's; ``fraction of the matmul bound`` = the bound's
time / the variant's (1 = nothing but the matmuls).

What "one update" is. MBOLD (``MBOLDRecipe.update``): one ``GCDistanceLoss`` update (TD3 with
twin critics, target policy smoothing, Lagrangian CQL over 10 uniform actions, actor, alpha;
critic, actor and alpha Adams; ``SoftUpdate``) on 64 relabelled transitions (50% geometric
positives, 50% proprio-neighbour negatives, exact-match success), plus one
``ResidualStatePredictor`` update (``MultiStepPredictionLoss``, 13 autoregressive steps) on 64
windows of 14 steps from a ``SliceSampler`` buffer. GOPlan (``GOPlanRecipe``'s pretraining
step): ``DynamicsEnsembleLoss``, then the discriminator and the generator of
``AdvantageWeightedCGANLoss``, then ``GoalValueLoss``, each with its Adam, and the target
``SoftUpdate`` every ``target_update_every`` steps, on ``batch_size`` transitions of a
``FutureUniformGoals`` buffer.

``--check`` builds a fresh ``recipe, loss modules`` and a ``plain torch`` with its parameters
copied in, feeds both the same sampled batches (the recipe's buffer samples, converted to
tensors) and the same random draws (``torch.manual_seed`` before each update: TD3's target
noise, then the CQL actions; the CGAN noise), and asserts equal losses (rtol 1e-4) at
``--check-steps`` consecutive updates, then equal parameters and targets; it also compares the
plain sampler's relabelled success / reward rate with the buffer's. ``--smoke`` runs the check
(2 updates) and then times every variant but the compiled one for 2 updates, on 20 episodes.

Data: no MuJoCo collection; a synthetic flat TensorDict with the keys, shapes and dtypes of
``load_lerobot_dataset`` (reach-v3: 200 episodes x 30 steps, obs 36 = two stacked 18-d frames,
goal = hand xyz = obs[0:3], proprio = obs[0:4]; FetchReach-v4: 200 x 50, obs 10, goal =
obs[0:3], proprio = obs). States follow random-walk hands so that relabelled goals, successes
and the normalisation statistics behave like real data.

Usage::

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_training.py --smoke   # seconds
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_training.py --check
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_training.py --threads 1
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_training.py --recipes mbold \
        --updates 200 --repeats 5 --threads 2
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/bench_training.py --profile 50
"""

from __future__ import annotations

import argparse
import cProfile
import io
import math
import os
import platform
import pstats
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import tensordict  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
import torchrl  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_goalplan._sampling import filter_correlated_noise  # noqa: E402
from torchrl_goalplan.data.relabel.knn import cross_episode_neighbors  # noqa: E402
from torchrl_goalplan.envs.tasks import get_task  # noqa: E402

RECIPES = ("mbold", "goplan")


# ============================================================================ matmul recording
@dataclass(frozen=True)
class MatMul:
    """One nn.Linear matmul of an update: ``(batch, m, k) @ (batch, k, n)`` and its backward."""

    batch: int
    m: int
    k: int
    n: int
    x_grad: bool  # autograd computes dX = dY @ W^T
    w_grad: bool  # autograd computes dW = X^T @ dY

    @property
    def flops(self) -> int:
        """Forward plus backward FLOPs (2 per multiply-add)."""
        one = 2 * self.batch * self.m * self.k * self.n
        return one * (1 + self.x_grad + self.w_grad)

    @property
    def forward_flops(self) -> int:
        """Forward FLOPs."""
        return 2 * self.batch * self.m * self.k * self.n


_RECORD: list[MatMul] | None = None


def _record(batch: int, x: torch.Tensor, k: int, n: int, w: torch.Tensor) -> None:
    if _RECORD is not None:
        grad = torch.is_grad_enabled()
        m = x.numel() // (k * batch)
        _RECORD.append(MatMul(batch, m, k, n, grad and x.requires_grad, grad and w.requires_grad))


def linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear`` (``w`` of shape ``(out, in)``), recorded for the matmul bound."""
    _record(1, x, w.shape[1], w.shape[0], w)
    return F.linear(x, w, b)


def stacked_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``E`` linear layers at once: ``x (E, M, in)``, ``w (E, out, in)``, ``b (E, out)``.

    TorchRL's twin critics (``vmap`` over stacked nn.Linear parameters).
    """
    _record(w.shape[0], x, w.shape[2], w.shape[1], w)
    return torch.baddbmm(b.unsqueeze(1), x, w.mT)


def ensemble_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``EnsembleLinear``: ``x (M, in)`` shared or ``(E, M, in)``, ``w (E, in, out)``."""
    if x.dim() == 2:
        x = x.expand(w.shape[0], *x.shape)
    _record(w.shape[0], x, w.shape[1], w.shape[2], w)
    return torch.baddbmm(b.unsqueeze(-2), x, w)


def record_matmuls(step: Callable[[], object]) -> list[MatMul]:
    """The matmuls that one call of ``step`` (a plain-torch update) runs."""
    global _RECORD
    _RECORD = []
    try:
        step()
        return _RECORD
    finally:
        _RECORD = None


def make_matmul_bound(ops: list[MatMul]) -> Callable[[int], None]:
    """``fn(n)``: ``n`` times the recorded matmuls (forward and backward), nothing else."""
    g = torch.Generator().manual_seed(0)
    calls: list[tuple[Callable, torch.Tensor, torch.Tensor, torch.Tensor]] = []
    for op in ops:
        shape = (op.batch,) if op.batch > 1 else ()
        mm = torch.bmm if op.batch > 1 else torch.mm
        x = torch.randn(*shape, op.m, op.k, generator=g)
        w = torch.randn(*shape, op.k, op.n, generator=g)
        dy = torch.randn(*shape, op.m, op.n, generator=g)
        calls.append((mm, x, w, torch.empty(*shape, op.m, op.n)))
        if op.x_grad:
            calls.append((mm, dy, w.mT, torch.empty(*shape, op.m, op.k)))
        if op.w_grad:
            calls.append((mm, x.mT, dy, torch.empty(*shape, op.k, op.n)))

    def run(n: int) -> None:
        for _ in range(n):
            for mm, a, b, out in calls:
                mm(a, b, out=out)

    return run


def clone_params(tensors) -> list[torch.Tensor]:
    """Independent leaf copies (``requires_grad=True``) of parameters."""
    return [t.detach().clone().requires_grad_(True) for t in tensors]


def soft_update(targets: list[torch.Tensor], sources: list[torch.Tensor], weight: float) -> None:
    """``target <- target + weight * (source - target)``, as TorchRL's ``SoftUpdate``."""
    with torch.no_grad():
        torch._foreach_lerp_(targets, [s.detach() for s in sources], weight)


# ============================================================================ synthetic data
def _episode_tensors(
    frames: torch.Tensor, action: torch.Tensor, desired: torch.Tensor, threshold: float
) -> TensorDict:
    """Flat ``load_lerobot_dataset``-style transitions from ``frames (E, T + 1, D)``."""
    e, t1, _ = frames.shape
    t = t1 - 1
    n = e * t
    obs, nobs = frames[:, :-1], frames[:, 1:]
    desired = desired[:, None].expand(e, t, desired.shape[-1])
    achieved, next_achieved = obs[..., :3], nobs[..., :3]
    success = (next_achieved - desired).norm(dim=-1, keepdim=True) <= threshold
    last = torch.zeros(e, t, 1, dtype=torch.bool)
    last[:, -1] = True
    return TensorDict(
        {
            "observation": obs.reshape(n, -1).clone(),
            "achieved_goal": achieved.reshape(n, -1).clone(),
            "desired_goal": desired.reshape(n, -1).clone(),
            "action": action.reshape(n, -1).clone(),
            "episode": torch.arange(e).repeat_interleave(t),
            "step": torch.arange(t).repeat(e),
            "next": {
                "observation": nobs.reshape(n, -1).clone(),
                "achieved_goal": next_achieved.reshape(n, -1).clone(),
                "desired_goal": desired.reshape(n, -1).clone(),
                "reward": success.reshape(n, 1).float(),
                "success": success.reshape(n, 1).clone(),
                "done": last.reshape(n, 1).clone(),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
                "truncated": last.reshape(n, 1).clone(),
            },
        },
        [n],
    )


def _correlated_actions(e: int, t: int, dim: int, g: torch.Generator) -> torch.Tensor:
    """Correlated-noise actions in [-1, 1] (PDDM's filter from rest, like the collection policy)."""
    noise = torch.randn(e, t, dim, generator=g) * 0.6
    return filter_correlated_noise(noise, 0.5, start="zero").clamp(-1.0, 1.0)


def synthetic_reach(num_episodes: int = 200, steps: int = 30, seed: int = 0) -> TensorDict:
    """reach-v3-shaped data: obs 36 (frame t, frame t - 1), goal = hand xyz, proprio obs[0:4]."""
    spec = get_task("reach-v3")
    g = torch.Generator().manual_seed(seed)
    e = num_episodes
    action = _correlated_actions(e, steps, spec.action_dim, g)
    lo, hi = torch.tensor([-0.1, 0.55, 0.15]), torch.tensor([0.1, 0.75, 0.25])
    hand0 = lo + (hi - lo) * torch.rand(e, 1, 3, generator=g)
    hand = torch.cat([hand0, hand0 + 0.01 * action[..., :3].cumsum(1)], 1)  # (E, T + 1, 3)
    grip = torch.cat([torch.ones(e, 1, 1), (1 + 0.1 * action[..., 3:].cumsum(1)).clamp(0, 1)], 1)
    obj = torch.cat([lo + (hi - lo) * torch.rand(e, 1, 3, generator=g), torch.zeros(e, 1, 11)], -1)
    obj[..., 3] = 1.0  # unit quaternion
    frame = torch.cat([hand, grip, obj.expand(e, steps + 1, 14)], -1)  # (E, T + 1, 18)
    prev = torch.cat([frame[:, :1], frame[:, :-1]], 1)
    frames = torch.cat([frame, prev], -1)
    assert frames.shape[-1] == spec.obs_dim
    desired = hand0[:, 0] + 0.05 * torch.randn(e, 3, generator=g)
    data = _episode_tensors(frames, action, desired, spec.success_threshold)
    idx = list(spec.proprio_indices)
    data["proprio"] = data["observation"][:, idx].clone()
    data["next", "proprio"] = data["next", "observation"][:, idx].clone()
    return data


def synthetic_fetch_reach(num_episodes: int = 200, steps: int = 50, seed: int = 0) -> TensorDict:
    """FetchReach-v4-shaped data: obs 10 (grip pos, gripper, velocities), goal = obs[0:3]."""
    spec = get_task("FetchReach-v4")
    g = torch.Generator().manual_seed(seed)
    e = num_episodes
    action = _correlated_actions(e, steps, spec.action_dim, g)
    pos0 = torch.tensor([1.34, 0.75, 0.53]) + 0.05 * torch.randn(e, 1, 3, generator=g)
    pos = torch.cat([pos0, pos0 + 0.03 * action[..., :3].cumsum(1)], 1)  # (E, T + 1, 3)
    finger = torch.cat(
        [torch.full((e, 1, 1), 0.02), (0.02 + 0.002 * action[..., 3:].cumsum(1)).clamp(0, 0.05)],
        1,
    )
    velp = torch.cat([torch.zeros(e, 1, 3), pos[:, 1:] - pos[:, :-1]], 1) / 0.04
    velf = torch.cat([torch.zeros(e, 1, 1), finger[:, 1:] - finger[:, :-1]], 1) / 0.04
    frames = torch.cat([pos, finger, finger, velp, velf, velf], -1)
    assert frames.shape[-1] == spec.obs_dim
    desired = pos0[:, 0] + 0.1 * torch.randn(e, 3, generator=g)
    data = _episode_tensors(frames, action, desired, spec.success_threshold)
    idx = list(spec.proprio_indices)
    data["proprio"] = data["observation"][:, idx].clone()
    data["next", "proprio"] = data["next", "observation"][:, idx].clone()
    return data


def episode_tables(episode: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per row: last index of its episode; per episode: first row and length."""
    n = episode.shape[0]
    last = torch.zeros(n, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    last[-1] = True
    ends = last.nonzero().squeeze(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    run = torch.cat([last.new_zeros(1, dtype=torch.long), last[:-1].long().cumsum(0)])
    return ends[run], starts, ends - starts + 1


# ============================================================================ recipes
@dataclass
class Recipe:
    """One recipe: its timed variants, a loss check and the loop to profile."""

    name: str
    settings: str
    variants: dict[str, Callable[[int], None]]
    bound_ops: list[MatMul]
    check: Callable[[int], list[str]]


LOSS_RTOL, LOSS_ATOL = 1e-4, 1e-6
# Parameters after a few Adam steps: float rounding (a different summation order) is amplified
# where a gradient is ~0 (a ReLU unit at its threshold), since Adam's first steps move every
# weight by ~lr whatever the gradient's size; hence an absolute tolerance of 0.1 lr (lr <= 1e-3).
PARAM_RTOL, PARAM_ATOL = 1e-4, 1e-4


def _close(name: str, a: torch.Tensor, b: torch.Tensor, rtol: float, atol: float) -> float:
    """Max abs difference of ``a`` (the recipe) and ``b`` (plain); raises beyond tolerance."""
    a, b = a.detach().double(), b.detach().double()
    err = (a - b).abs().max().item()
    ok = bool(((a - b).abs() <= atol + rtol * b.abs()).all())
    if not ok:
        bad = ((a - b).abs() - atol - rtol * b.abs()).flatten().argmax()
        raise AssertionError(
            f"{name}: max |diff| {err:.2e}; worst element recipe {a.flatten()[bad].item()} vs "
            f"plain {b.flatten()[bad].item()}"
        )
    return err


def compare(history: list[tuple[dict, dict]], params_ref: dict, params_plain: dict) -> list[str]:
    """Asserts equal losses at every step and equal parameters after them; returns a report."""
    lines = []
    for name in history[0][0]:
        errs = [
            _close(f"step {k} {name}", lt[name], lp[name], LOSS_RTOL, LOSS_ATOL)
            for k, (lt, lp) in enumerate(history)
        ]
        values = ", ".join(f"{float(lt[name].detach()):.6g}" for lt, _ in history)
        lines.append(f"{name}: recipe [{values}]; max |recipe - plain| {max(errs):.1e}")
    for name, tensors in params_ref.items():
        errs = [
            _close(f"{name}[{i}]", a, b, PARAM_RTOL, PARAM_ATOL)
            for i, (a, b) in enumerate(zip(tensors, params_plain[name], strict=True))
        ]
        lines.append(
            f"{name} ({len(tensors)} tensors) after {len(history)} updates: "
            f"max |recipe - plain| {max(errs):.1e}"
        )
    return lines


# ---------------------------------------------------------------------------- MBOLD
class MboldModules:
    """``torchrl-goalplan train mbold``'s reference update through the TorchRL loss modules.

    An :class:`~torchrl_goalplan.recipes.MBOLDRecipe` with ``impl="modules"``: its buffers,
    networks, losses and optimisers, stepped by ``MBOLDRecipe._update_modules`` (what
    ``MBOLDRecipe.update`` runs for ``impl: modules``), so that ``--check`` can feed it given
    batches.
    """

    def __init__(self, args, data: TensorDict) -> None:
        from torchrl_goalplan.recipes import MBOLDConfig, MBOLDRecipe

        self.cfg = MBOLDConfig(
            task="reach-v3", num_threads=args.threads, seed=args.seed, impl="modules"
        )
        torch.manual_seed(args.seed)
        self.recipe = MBOLDRecipe(self.cfg)
        self.recipe.setup(data)
        self.distance_loss = self.recipe.distance_loss
        self.predictor = self.recipe.predictor
        self.prediction_loss = self.recipe.prediction_loss
        self.step_count = 0

    def sample(self) -> tuple[TensorDict, TensorDict]:
        """The recipe's relabelled distance batch and ``[B, h + 1]`` predictor windows."""
        return self.recipe.sample()

    def step(self, batch: TensorDict | None = None, windows: TensorDict | None = None):
        """One distance update and one predictor update (given batches, or sampled)."""
        if batch is None:
            batch, windows = self.sample()
        out, pout = self.recipe._update_modules(self.step_count, batch, windows)
        self.step_count += 1
        return out, pout

    def run(self, n: int) -> None:
        """``n`` updates."""
        for _ in range(n):
            self.step()

    def losses(self, out, pout) -> dict[str, torch.Tensor]:
        """The loss values of one step."""
        keys = ("loss_qvalue", "loss_cql", "loss_alpha", "loss_actor", "cql_penalty")
        return {**{k: out[k] for k in keys}, "loss_prediction": pout["loss_prediction"]}

    def parameters(self) -> dict[str, list[torch.Tensor]]:
        """Trained parameters and targets, in the plain version's order."""
        dl = self.distance_loss

        def weights(td):
            return [v for k, v in td.items(True, True) if k[-1] in ("weight", "bias")]

        return {
            "actor": weights(dl.actor_network_params),
            "critic": weights(dl.qvalue_network_params),
            "target_actor": weights(dl.target_actor_network_params),
            "target_critic": weights(dl.target_qvalue_network_params),
            "log_alpha": [dl.log_alpha],
            "predictor": list(self.predictor.net.parameters()),
        }


class MboldPlain:
    """The same MBOLD update in plain torch tensors (same math, same shapes)."""

    def __init__(self, data: TensorDict, ref: MboldModules) -> None:
        cfg = self.cfg = ref.cfg
        spec = get_task(cfg.task)
        if not (cfg.input_norm and cfg.relative_goal):
            raise NotImplementedError("plain MBOLD mirrors distance_input_norm + relative goal")
        if cfg.random_goal_fraction or cfg.train_success != "exact" or cfg.policy_delay != 1:
            raise NotImplementedError("plain MBOLD mirrors the default goal and actor settings")
        dl = ref.distance_loss
        self.gamma = float(dl.value_estimator.gamma)
        self.policy_noise, self.noise_clip = float(dl.policy_noise), float(dl.noise_clip)
        self.low, self.high = float(dl.min_action), float(dl.max_action)
        self.r_step, self.r_goal = dl.reward_scheme
        self.cql_tau, self.cql_weight = dl.cql_tau, dl.cql_weight
        self.num_random = dl.num_random_actions
        self.polyak = cfg.polyak
        anet = dl.actor_network.module  # StandardizedInputs
        self.goal_slice = anet.goal_slice
        self.obs_loc, self.obs_scale = (
            anet.observation_norm.loc.clone(),
            anet.observation_norm.scale.clone(),
        )
        self.goal_loc, self.goal_scale = anet.goal_norm.loc.clone(), anet.goal_norm.scale.clone()
        p = ref.parameters()
        self.actor = clone_params(p["actor"])
        self.critic = clone_params(p["critic"])
        self.target_actor = [t.detach().clone() for t in p["target_actor"]]
        self.target_critic = [t.detach().clone() for t in p["target_critic"]]
        self.log_alpha = clone_params(p["log_alpha"])[0]
        self.predictor = clone_params(p["predictor"])
        pred = ref.predictor
        self.p_obs_loc, self.p_obs_scale = (
            pred.observation_norm.loc.clone(),
            pred.observation_norm.scale.clone(),
        )
        self.p_diff_loc, self.p_diff_scale = (
            pred.difference_norm.loc.clone(),
            pred.difference_norm.scale.clone(),
        )
        self.p_delta_scale = pred.delta_norm.scale.clone()
        half = spec.obs_dim // 2
        assert pred.diff_first.tolist() == list(range(half)), "velocity features expected"
        self.half = half
        err = ref.prediction_loss.error_scale
        self.error_scale = None if err is None else err.clone()
        self.horizon = cfg.cem_horizon
        lr = cfg.distance_lr
        self.opt_critic = torch.optim.Adam(self.critic, lr=lr)
        self.opt_actor = torch.optim.Adam(self.actor, lr=lr)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr)
        self.opt_pred = torch.optim.Adam(self.predictor, lr=cfg.predictor_lr)
        # flat storage and the sampling tables (setup, not timed)
        self.obs, self.next_obs = data["observation"], data["next", "observation"]
        self.ag, self.next_ag = data["achieved_goal"], data["next", "achieved_goal"]
        self.action, self.episode = data["action"], data["episode"]
        self.end, self.ep_start, self.ep_len = episode_tables(self.episode)
        if self.ep_len.min() < self.horizon + 1:
            raise ValueError("episodes shorter than the predictor window")
        run = torch.cat([torch.zeros(1, dtype=torch.long), (self.episode.diff() != 0).cumsum(0)])
        self.neighbors, _ = cross_episode_neighbors(data["proprio"], run, 1)
        self.batch_size = cfg.distance_batch_size
        self.num_pos = round(self.batch_size * (1.0 - cfg.negative_fraction))
        self.log1m_p = math.log1p(-cfg.geometric_p)

    # -- sampling (GoalRelabelReplayBuffer: geometric positives, proprio negatives) ---------
    def sample(self) -> dict[str, torch.Tensor]:
        """A relabelled distance batch: what the update reads, as tensors."""
        b, npos = self.batch_size, self.num_pos
        idx = torch.randint(self.obs.shape[0], (b,))
        u = torch.rand(npos)
        delta = (torch.log1p(-u) / self.log1m_p).floor().long() + 1
        j = torch.minimum(idx[:npos] + delta - 1, self.end[idx[:npos]])
        goal = torch.cat([self.next_ag[j], self.ag[self.neighbors[idx[npos:], 0]]])
        success = (self.next_ag[idx] == goal).all(-1, keepdim=True)
        return {
            "obs": self.obs[idx],
            "goal": goal,
            "next_obs": self.next_obs[idx],
            "next_goal": goal,
            "action": self.action[idx],
            "success": success,
            "terminated": success,  # terminate_on_success
        }

    def sample_windows(self) -> dict[str, torch.Tensor]:
        """``predictor_batch_size`` windows of ``h + 1`` steps inside episodes (SliceSampler)."""
        b, w = self.cfg.predictor_batch_size, self.horizon + 1
        ep = torch.randint(self.ep_start.shape[0], (b,))
        start = self.ep_start[ep] + (torch.rand(b) * (self.ep_len[ep] - w + 1)).long()
        idx = (start[:, None] + torch.arange(w)).reshape(-1)
        return {
            "obs": self.obs[idx].reshape(b, w, -1),
            "action": self.action[idx].reshape(b, w, -1),
            "episode": self.episode[idx].reshape(b, w),
        }

    @staticmethod
    def batch_from_td(batch: TensorDict) -> dict[str, torch.Tensor]:
        """The recipe's sampled TensorDict -> the plain batch (for ``--check``)."""
        return {
            "obs": batch["observation"],
            "goal": batch["desired_goal"],
            "next_obs": batch["next", "observation"],
            "next_goal": batch["next", "desired_goal"],
            "action": batch["action"],
            "success": batch["next", "success"],
            "terminated": batch["next", "terminated"],
        }

    @staticmethod
    def windows_from_td(windows: TensorDict) -> dict[str, torch.Tensor]:
        """The recipe's ``[B, h + 1]`` windows -> the plain windows (for ``--check``)."""
        return {
            "obs": windows["observation"],
            "action": windows["action"],
            "episode": windows["episode"],
        }

    # -- networks ---------------------------------------------------------------------------
    def _inputs(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """StandardizedInputs: ``[(s - mu) / sd, (g - s[hand]) / 1 cm, (g - mu) / sd]``."""
        sn = (s - self.obs_loc) / self.obs_scale
        rel = (g - s[..., self.goal_slice]) / 0.01
        gn = (g - self.goal_loc) / self.goal_scale
        return torch.cat([sn, rel, gn], -1)

    def actor_fn(self, s, g, params) -> torch.Tensor:
        """``tanh(MLP([s, g]))``."""
        w0, b0, w1, b1, w2, b2 = params
        h = torch.relu(linear(self._inputs(s, g), w0, b0))
        h = torch.relu(linear(h, w1, b1))
        return torch.tanh(linear(h, w2, b2))

    def critic_fn(self, s, g, a, params) -> torch.Tensor:
        """Both critics ``Q_i(s, a, g)`` -> ``(2, *B)`` (stacked weights, batched matmuls)."""
        x = torch.cat([self._inputs(s, g), a], -1)
        batch = x.shape[:-1]
        w0, b0, w1, b1, w2, b2 = params
        x = x.reshape(1, -1, x.shape[-1]).expand(w0.shape[0], -1, -1)
        h = torch.relu(stacked_linear(x, w0, b0))
        h = torch.relu(stacked_linear(h, w1, b1))
        return stacked_linear(h, w2, b2).reshape(w0.shape[0], *batch)

    def predict(self, s0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """ResidualStatePredictor: ``s' = s + sd_delta * f(s, s[:18] - s[18:], a)``."""
        w0, b0, w1, b1, w2, b2 = self.predictor
        state, preds = s0, []
        for k in range(actions.shape[-2]):
            diff = state[..., : self.half] - state[..., self.half :]
            x = torch.cat(
                [
                    (state - self.p_obs_loc) / self.p_obs_scale,
                    (diff - self.p_diff_loc) / self.p_diff_scale,
                    actions[..., k, :],
                ],
                -1,
            )
            h = torch.relu(linear(x, w0, b0))
            h = torch.relu(linear(h, w1, b1))
            state = state + self.p_delta_scale * linear(h, w2, b2)
            preds.append(state)
        return torch.stack(preds, -2)

    # -- the update -------------------------------------------------------------------------
    def step(self, batch: dict | None = None, windows: dict | None = None) -> dict:
        """One distance update and one predictor update; returns the losses (tensors)."""
        if batch is None:
            batch = self.sample()
        s, g, a = batch["obs"], batch["goal"], batch["action"]
        # actor: -Q_1(s, pi(s, g), g), critic parameters detached
        q_pi = self.critic_fn(
            s, g, self.actor_fn(s, g, self.actor), [p.detach() for p in self.critic]
        )
        loss_actor = -q_pi[0].mean()
        # critics: TD3 backup on the goal-reaching MDP, target policy smoothing
        noise = (torch.randn_like(a) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
        with torch.no_grad():
            s2, g2 = batch["next_obs"], batch["next_goal"]
            a2 = (self.actor_fn(s2, g2, self.target_actor) + noise).clamp(self.low, self.high)
            q2 = self.critic_fn(s2, g2, a2, self.target_critic).min(0)[0]
        success = batch["success"]
        reward = torch.where(success, self.r_goal, self.r_step).to(s.dtype)
        terminated = batch["terminated"] | success
        target = (reward + self.gamma * (~terminated).int() * q2.unsqueeze(-1)).squeeze(-1)
        q = self.critic_fn(s, g, a, self.critic)  # (2, B)
        loss_q = (q - target).pow(2).sum(0).mean()
        # Lagrangian CQL over num_random uniform actions
        n = self.num_random
        u = torch.rand((n, *a.shape), dtype=a.dtype)
        actions = torch.cat([a.unsqueeze(0), self.low + (self.high - self.low) * u], 0)
        qs = self.critic_fn(
            s.expand(n + 1, *s.shape), g.expand(n + 1, *g.shape), actions, self.critic
        )
        log_density = -math.log(self.high - self.low) * a.shape[-1]
        random_value = torch.logsumexp(qs[:, 1:] - log_density, dim=1) - math.log(n)
        penalty = (random_value - qs[:, 0]).mean(0).mean()
        loss_cql = self.cql_weight * self.log_alpha.detach().exp() * (penalty - self.cql_tau)
        loss_alpha = -self.log_alpha.exp() * (penalty.detach() - self.cql_tau)
        total = loss_q + loss_cql + loss_alpha + loss_actor
        for opt in (self.opt_critic, self.opt_actor, self.opt_alpha):
            opt.zero_grad()
        total.backward()
        self.opt_critic.step()
        self.opt_alpha.step()
        self.opt_actor.step()
        weight = 1.0 - self.polyak
        soft_update(self.target_actor, self.actor, weight)
        soft_update(self.target_critic, self.critic, weight)
        # predictor: Eq. 1 on [B, h + 1] windows
        if windows is None:
            windows = self.sample_windows()
        obs, act = windows["obs"], windows["action"]
        err = self.predict(obs[:, 0], act[:, :-1]) - obs[:, 1:]
        if self.error_scale is not None:
            err = err / self.error_scale
        sq = err.pow(2).sum(-1)
        ep = windows["episode"]
        w = (ep[:, 1:] == ep[:, :1]).to(sq.dtype)
        loss_pred = (sq * w).sum() / w.sum().clamp_min(1.0)
        self.opt_pred.zero_grad()
        loss_pred.backward()
        self.opt_pred.step()
        return {
            "loss_qvalue": loss_q,
            "loss_cql": loss_cql,
            "loss_alpha": loss_alpha,
            "loss_actor": loss_actor,
            "cql_penalty": penalty,
            "loss_prediction": loss_pred,
        }

    def run(self, n: int) -> None:
        """``n`` updates."""
        for _ in range(n):
            self.step()

    def parameters(self) -> dict[str, list[torch.Tensor]]:
        """Trained parameters and targets, in the recipe's order."""
        return {
            "actor": self.actor,
            "critic": self.critic,
            "target_actor": self.target_actor,
            "target_critic": self.target_critic,
            "log_alpha": [self.log_alpha],
            "predictor": self.predictor,
        }


def build_mbold(args) -> Recipe:
    """The MBOLD state recipe (reach-v3) at its default settings."""
    from torchrl_goalplan.recipes import MBOLDConfig

    steps = MBOLDConfig(task="reach-v3").episode_steps
    data = synthetic_reach(args.episodes or 200, steps, seed=args.seed)
    ref = MboldModules(args, data)
    cfg = ref.cfg
    plain = MboldPlain(data, ref)
    ops = record_matmuls(MboldPlain(data, ref).step)

    def check(steps: int) -> list[str]:
        m = MboldModules(args, data)
        torch.manual_seed(args.seed + 1)
        p = MboldPlain(data, m)
        history = []
        for k in range(steps):
            batch, windows = m.sample()
            torch.manual_seed(1000 + k)  # same target-noise and CQL actions in both
            lm = m.losses(*m.step(batch, windows))
            torch.manual_seed(1000 + k)
            history.append((lm, p.step(p.batch_from_td(batch), p.windows_from_td(windows))))
        lines = compare(history, m.parameters(), p.parameters())
        # the plain sampler: same goal mix as the buffer (success rate of relabelled goals)
        n = 200
        s_ref = sum(float(m.sample()[0]["next", "success"].float().mean()) for _ in range(n))
        s_plain = sum(float(p.sample()["success"].float().mean()) for _ in range(n))
        lines.append(
            f"relabelled success fraction over {n} batches: buffer {s_ref / n:.3f}, "
            f"plain sampler {s_plain / n:.3f} (geometric positives hit s_t+1 with p = 0.3)"
        )
        return lines

    settings = (
        f"reach-v3 synthetic {data['episode'].unique().numel()} episodes x {cfg.episode_steps}; "
        f"critic/actor {cfg.distance_cells}, batch {cfg.distance_batch_size}, "
        f"10 CQL actions, twin critics; predictor {cfg.predictor_cells}, "
        f"{cfg.predictor_batch_size} windows x {cfg.cem_horizon + 1}"
    )
    variants = {
        "recipe, loss modules": ref.run,
        "recipe, fused (default)": mbold_recipe_loop(args, data, impl="fused"),
        "recipe, fused + compile": mbold_recipe_loop(args, data, impl="fused", compile=True),
        "plain torch": plain.run,
        "matmul bound": make_matmul_bound(ops),
    }
    if args.no_compile:
        del variants["recipe, fused + compile"]
    return Recipe(
        name="MBOLD state (torchrl-goalplan train mbold)",
        settings=settings,
        variants=variants,
        bound_ops=ops,
        check=check,
    )


def mbold_recipe_loop(args, data: TensorDict, **overrides) -> Callable[[int], None]:
    """``torchrl-goalplan train mbold``'s update (``MBOLDRecipe.update``) at the same settings."""
    from torchrl_goalplan.recipes import MBOLDConfig, MBOLDRecipe

    cfg = MBOLDConfig(task="reach-v3", num_threads=args.threads, seed=args.seed, **overrides)
    torch.manual_seed(args.seed)
    recipe = MBOLDRecipe(cfg)
    recipe.setup(data)
    step = [0]

    def run(n: int) -> None:
        for _ in range(n):
            recipe.update(step[0])
            step[0] += 1

    return run


# ---------------------------------------------------------------------------- GOPlan
class GoplanModules:
    """``torchrl-goalplan train goplan --preset quick``'s pretraining update, loss modules.

    A :class:`~torchrl_goalplan.recipes.GOPlanRecipe` with ``impl="modules"``, stepped by
    ``GOPlanRecipe._pretrain_step`` (what ``GOPlanRecipe.update`` runs in the pretraining
    phase), which takes a given batch for ``--check``.
    """

    KEYS = ("loss_dynamics", "loss_discriminator", "loss_generator", "loss_value", "weight")

    def __init__(self, args, data: TensorDict) -> None:
        from torchrl_goalplan.recipes import GOPlanConfig, GOPlanRecipe

        cfg = GOPlanConfig.from_sources(preset="quick", overrides={"impl": ["modules"]})
        cfg.num_threads, cfg.seed = args.threads, args.seed
        self.cfg = cfg
        torch.manual_seed(args.seed)
        self.recipe = r = GOPlanRecipe(cfg)
        r.setup(data)
        self.rb, self.generator, self.discriminator = r.rb, r.generator, r.discriminator
        self.value, self.dynamics = r.value, r.dynamics
        self.prior_loss, self.value_loss = r.prior_loss, r.value_loss
        self.step_count = 0

    def step(self, batch: TensorDict | None = None) -> dict[str, torch.Tensor]:
        """One pretraining step (dynamics, discriminator, generator, value; target update)."""
        step = self.step_count % self.cfg.pretrain_steps  # stay in the pretraining phase
        out = self.recipe._pretrain_step(step, batch)
        self.step_count += 1
        return {k: out[f"pretrain/{k}"] for k in self.KEYS}

    def run(self, n: int) -> None:
        """``n`` updates."""
        for _ in range(n):
            self.step()

    def parameters(self) -> dict[str, list[torch.Tensor]]:
        """Trained parameters (and the target value), in the plain version's order."""
        g = self.generator.module
        d = self.discriminator.module
        v = self.value.module
        target = [
            t
            for k, t in self.value_loss.target_value_network_params.items(True, True)
            if k[-1] in ("weight", "bias")
        ]
        return {
            "generator": [
                g.context_layer.weight,
                g.context_layer.bias,
                g.noise_layer.weight,
                *(p for layer in g.hidden for p in layer.parameters()),
                g.head.weight,
                g.head.bias,
                *(p for norm in g.norms for p in norm.parameters()),
            ],
            "generator_bn_stats": [
                t for norm in g.norms for t in (norm.running_mean, norm.running_var)
            ],
            "discriminator": list(d.mlp.parameters()),
            "value": list(v.mlp.parameters()),
            "target_value": target,
            "dynamics": [
                t for layer in self.dynamics.net.layers for t in (layer.weight, layer.bias)
            ],
        }


class GoplanPlain:
    """GOPlan's pretraining update in plain torch tensors (same math, same shapes)."""

    def __init__(self, data: TensorDict, ref: GoplanModules) -> None:
        cfg = self.cfg = ref.cfg
        if cfg.fake_weighting != "none":
            raise NotImplementedError("plain GOPlan mirrors fake_weighting='none'")
        p = ref.parameters()
        g, d, v = ref.generator.module, ref.discriminator.module, ref.value.module
        self.gen = clone_params(p["generator"])
        self.bn_stats = [t.clone() for t in p["generator_bn_stats"]]
        self.bn_eps = [norm.eps for norm in g.norms]
        self.bn_momentum = [norm.momentum for norm in g.norms]
        self.disc = clone_params(p["discriminator"])
        self.value = clone_params(p["value"])
        self.target_value = [t.detach().clone() for t in p["target_value"]]
        self.dyn = clone_params(p["dynamics"])
        self.norm = {
            name: (net.observation_norm.loc.clone(), net.observation_norm.scale.clone(),
                   net.goal_norm.loc.clone(), net.goal_norm.scale.clone())
            for name, net in (("gen", g), ("disc", d), ("value", v))
        }  # fmt: skip
        dyn = ref.dynamics
        self.dyn_obs_loc = dyn.observation_norm.loc.clone()
        self.dyn_obs_scale = dyn.observation_norm.scale.clone()
        loc, scale = dyn._delta_loc_scale()
        self.dyn_delta_loc, self.dyn_delta_scale = loc.clone(), scale.clone()
        self.noise_dim = g.noise_dim
        self.leaky = d.mlp[1].negative_slope
        self.clip = d.clip
        pl = ref.prior_loss
        self.beta, self.max_weight, self.offset = pl.beta, pl.max_weight, pl.weight_offset
        self.gamma = ref.value_loss.gamma
        assert pl.stop_bootstrap_on_success and ref.value_loss.stop_bootstrap_on_success
        self.opt = {
            "generator": torch.optim.Adam(self.gen, lr=cfg.generator_lr),
            "discriminator": torch.optim.Adam(self.disc, lr=cfg.discriminator_lr),
            "value": torch.optim.Adam(self.value, lr=cfg.value_lr),
            "dynamics": torch.optim.Adam(self.dyn, lr=cfg.dynamics_lr),
        }
        self.obs, self.next_obs = data["observation"], data["next", "observation"]
        self.next_ag, self.action = data["next", "achieved_goal"], data["action"]
        self.end, _, _ = episode_tables(data["episode"])
        self.threshold = ref.rb.relabeler.success_fn.threshold
        self.step_count = 0

    # -- sampling (GoalRelabelReplayBuffer with FutureUniformGoals, probability 1) ---------
    def sample(self) -> dict[str, torch.Tensor]:
        """A relabelled batch: what the update reads, as tensors."""
        b = self.cfg.batch_size
        idx = torch.randint(self.obs.shape[0], (b,))
        span = self.end[idx] - idx + 1
        j = idx + (torch.rand(b) * span).long().clamp_max(span - 1)
        goal = self.next_ag[j]
        success = (self.next_ag[idx] - goal).norm(dim=-1, keepdim=True) <= self.threshold
        return {
            "obs": self.obs[idx],
            "goal": goal,
            "next_obs": self.next_obs[idx],
            "action": self.action[idx],
            "reward": success.float(),
        }

    @staticmethod
    def batch_from_td(batch: TensorDict) -> dict[str, torch.Tensor]:
        """The recipe's sampled TensorDict -> the plain batch (for ``--check``)."""
        return {
            "obs": batch["observation"],
            "goal": batch["desired_goal"],
            "next_obs": batch["next", "observation"],
            "action": batch["action"],
            "reward": batch["next", "reward"],
        }

    # -- networks ---------------------------------------------------------------------------
    def _sg(self, name: str, s: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, ...]:
        oloc, oscale, gloc, gscale = self.norm[name]
        return (s - oloc) / oscale, (g - gloc) / gscale

    def value_fn(self, s, g, params) -> torch.Tensor:
        """``V(s, g)``: MLP on standardised ``[s, g]``, ``(B, 1)``."""
        w0, b0, w1, b1, w2, b2 = params
        h = torch.relu(linear(torch.cat(self._sg("value", s, g), -1), w0, b0))
        h = torch.relu(linear(h, w1, b1))
        return linear(h, w2, b2)

    def disc_fn(self, s, a, g, params) -> torch.Tensor:
        """``D(s, a, g) = clip(sigmoid(MLP([s, a, g])))``, ``(B, 1)``."""
        sn, gn = self._sg("disc", s, g)
        w0, b0, w1, b1, w2, b2 = params
        h = F.leaky_relu(linear(torch.cat([sn, a, gn], -1), w0, b0), self.leaky)
        h = F.leaky_relu(linear(h, w1, b1), self.leaky)
        return torch.sigmoid(linear(h, w2, b2)).clamp(*self.clip)

    def gen_fn(self, s, g) -> torch.Tensor:
        """``tanh(f(s, g, z))``, ``z ~ N(0, I)``, batch norm in training mode."""
        wc, bc, wz, w1, b1, wh, bh, n0w, n0b, n1w, n1b = self.gen
        rm0, rv0, rm1, rv1 = self.bn_stats
        sn, gn = self._sg("gen", s, g)
        context = linear(torch.cat([sn, gn], -1), wc, bc)
        z = torch.randn((*context.shape[:-1], self.noise_dim), dtype=context.dtype)
        x = context + linear(z, wz)
        x = F.batch_norm(x, rm0, rv0, n0w, n0b, True, self.bn_momentum[0], self.bn_eps[0])
        x = torch.relu(x)
        x = F.batch_norm(linear(x, w1, b1), rm1, rv1, n1w, n1b, True, self.bn_momentum[1],
                         self.bn_eps[1])  # fmt: skip
        return torch.tanh(linear(torch.relu(x), wh, bh))

    def dyn_fn(self, s, a) -> torch.Tensor:
        """Every member's normalised residual, ``(N, B, D)`` (stacked ensemble weights)."""
        w0, b0, w1, b1, w2, b2 = self.dyn
        x = torch.cat([(s - self.dyn_obs_loc) / self.dyn_obs_scale, a], -1)
        h = torch.relu(ensemble_linear(x, w0, b0))
        h = torch.relu(ensemble_linear(h, w1, b1))
        return ensemble_linear(h, w2, b2)

    @staticmethod
    def _update(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    # -- the update -------------------------------------------------------------------------
    def step(self, batch: dict | None = None) -> dict[str, torch.Tensor]:
        """Dynamics, discriminator, generator and value updates; returns the losses."""
        if batch is None:
            batch = self.sample()
        s, g, a, s2, r = (batch[k] for k in ("obs", "goal", "action", "next_obs", "reward"))
        # dynamics ensemble: MSE on the normalised residual, summed over members
        target = (s2 - s - self.dyn_delta_loc) / self.dyn_delta_scale
        pred = self.dyn_fn(s, a)
        loss_dyn = (pred - target).pow(2).reshape(pred.shape[0], -1).mean(-1).sum()
        self._update(self.opt["dynamics"], loss_dyn)
        # discriminator (Eq. 7), advantage-weighted real term
        with torch.no_grad():
            adv = r + (1.0 - r) * self.gamma * self.value_fn(s2, g, self.value)
            adv = adv - self.value_fn(s, g, self.value)
        w = torch.exp(self.beta * adv + self.offset).clamp(0.0, self.max_weight)
        with torch.no_grad():
            fake = self.gen_fn(s, g)
        d_real = self.disc_fn(s, a, g, self.disc)
        d_fake = self.disc_fn(s, fake, g, self.disc)
        loss_d = -(w * torch.log(d_real)).mean() - torch.log1p(-d_fake).mean()
        self._update(self.opt["discriminator"], loss_d)
        # generator (Eq. 8) against the updated, detached discriminator
        d_fake = self.disc_fn(s, self.gen_fn(s, g), g, [p.detach() for p in self.disc])
        loss_g = torch.log1p(-d_fake).mean()
        self._update(self.opt["generator"], loss_g)
        # value (Eq. 6) against the target network
        with torch.no_grad():
            y = r + (1.0 - r) * self.gamma * self.value_fn(s2, g, self.target_value)
        loss_v = (self.value_fn(s, g, self.value) - y).pow(2).mean()
        self._update(self.opt["value"], loss_v)
        if self.step_count % self.cfg.target_update_every == 0:
            soft_update(self.target_value, self.value, self.cfg.tau)
        self.step_count += 1
        return {
            "loss_dynamics": loss_dyn,
            "loss_discriminator": loss_d,
            "loss_generator": loss_g,
            "loss_value": loss_v,
            "weight": w.mean(),
        }

    def run(self, n: int) -> None:
        """``n`` updates."""
        for _ in range(n):
            self.step()

    def parameters(self) -> dict[str, list[torch.Tensor]]:
        """Trained parameters and the target value, in the recipe's order."""
        return {
            "generator": self.gen,
            "generator_bn_stats": self.bn_stats,
            "discriminator": self.disc,
            "value": self.value,
            "target_value": self.target_value,
            "dynamics": self.dyn,
        }


def build_goplan(args) -> Recipe:
    """GOPlan pretraining (FetchReach-v4) with the ``quick`` preset's networks and batch."""
    from torchrl_goalplan.recipes import GOPlanConfig

    quick = GOPlanConfig.from_sources(preset="quick")
    data = synthetic_fetch_reach(
        args.episodes or quick.num_episodes, quick.episode_steps, args.seed
    )
    ref = GoplanModules(args, data)
    cfg = ref.cfg
    plain = GoplanPlain(data, ref)
    ops = record_matmuls(GoplanPlain(data, ref).step)

    def check(steps: int) -> list[str]:
        m = GoplanModules(args, data)
        p = GoplanPlain(data, m)
        history = []
        for k in range(steps):
            batch = m.rb.sample()
            torch.manual_seed(2000 + k)  # same generator noise in both
            lm = m.step(batch)
            torch.manual_seed(2000 + k)
            history.append((lm, p.step(p.batch_from_td(batch))))
        lines = compare(history, m.parameters(), p.parameters())
        n = 100
        r_ref = sum(float(m.rb.sample()["next", "reward"].mean()) for _ in range(n))
        r_plain = sum(float(p.sample()["reward"].mean()) for _ in range(n))
        lines.append(
            f"relabelled reward over {n} batches: buffer {r_ref / n:.3f}, "
            f"plain sampler {r_plain / n:.3f}"
        )
        return lines

    settings = (
        f"FetchReach-v4 synthetic {data['episode'].unique().numel()} episodes x "
        f"{cfg.episode_steps}; quick preset: GAN {cfg.gan_cells}x2 (noise {cfg.noise_dim}), "
        f"V {cfg.value_cells}x2, dynamics {cfg.dyn_members} x {cfg.dyn_cells}x2, batch "
        f"{cfg.batch_size}; target update every {cfg.target_update_every} steps"
    )
    return Recipe(
        name="GOPlan pretraining (torchrl-goalplan train goplan --preset quick)",
        settings=settings,
        variants={
            "recipe, loss modules": ref.run,
            "recipe, fused (default)": goplan_recipe_loop(args, data, impl="fused"),
            "plain torch": plain.run,
            "matmul bound": make_matmul_bound(ops),
        },
        bound_ops=ops,
        check=check,
    )


def goplan_recipe_loop(args, data: TensorDict, **overrides) -> Callable[[int], None]:
    """``torchrl-goalplan train goplan --preset quick``'s pretraining step, same settings."""
    from torchrl_goalplan.recipes import GOPlanConfig, GOPlanRecipe

    cfg = GOPlanConfig.from_sources(
        preset="quick", overrides={k: [v] for k, v in overrides.items()}
    )
    cfg.num_threads, cfg.seed = args.threads, args.seed
    torch.manual_seed(args.seed)
    recipe = GOPlanRecipe(cfg)
    recipe.setup(data)
    step = [0]

    def run(n: int) -> None:
        for _ in range(n):
            recipe.update(step[0] % cfg.pretrain_steps)  # stay in the pretraining phase
            step[0] += 1

    return run


BUILDERS = {"mbold": build_mbold, "goplan": build_goplan}
#: the variant the others are compared with (``x loss modules``)
BASELINE = "recipe, loss modules"


# ============================================================================ timing, report
def time_variants(
    variants: dict[str, Callable[[int], None]], updates: int, repeats: int, warmup: int
) -> dict[str, float]:
    """Best seconds per update of each variant, timed interleaved."""
    for fn in variants.values():
        fn(warmup)
    best = dict.fromkeys(variants, math.inf)
    for _ in range(repeats):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn(updates)
            best[name] = min(best[name], (time.perf_counter() - t0) / updates)
    return best


def print_table(recipe: Recipe, seconds: dict[str, float]) -> None:
    """The markdown table of one recipe."""
    base = seconds.get(BASELINE)
    bound = seconds.get("matmul bound")
    print("| variant | updates/s | x loss modules | ms/update | fraction of the matmul bound |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, sec in seconds.items():
        x_base = f"{base / sec:.2f}" if base else "-"
        frac = f"{bound / sec:.3f}" if bound else "-"
        print(f"| {name} | {1.0 / sec:.1f} | {x_base} | {1e3 * sec:.2f} | {frac} |")
    flops = sum(op.flops for op in recipe.bound_ops)
    fwd = sum(op.forward_flops for op in recipe.bound_ops)
    if bound:
        print(
            f"\nmatmul bound: {len(recipe.bound_ops)} nn.Linear matmuls per update, "
            f"{flops / 1e6:.1f} MFLOP forward + backward ({flops / fwd:.2f}x the forward "
            f"{fwd / 1e6:.1f} MFLOP), {flops / bound / 1e9:.1f} GFLOP/s when timed alone"
        )


def cpu_model() -> str:
    """``model name`` of /proc/cpuinfo with its family and model numbers (or platform.processor()).

    The numbers tell CPU generations apart where the name does not (``AMD EPYC`` on a Zen 1
    and on a Zen 2 virtual machine).
    """
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or "unknown"
    fields: dict[str, str] = {}
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name", platform.processor() or "unknown")
    if "cpu family" in fields:
        name += f" (family {fields['cpu family']}, model {fields.get('model', '?')})"
    return name


def profile(recipe: Recipe, name: str, updates: int, top: int) -> None:
    """cProfile and torch.profiler of ``updates`` updates of one variant."""
    run = recipe.variants[name]
    run(5)  # warm-up (buffer preparation, lazy init)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    run(updates)
    prof.disable()
    wall = time.perf_counter() - t0
    stream = io.StringIO()
    stats = pstats.Stats(prof, stream=stream)
    stats.sort_stats("tottime").print_stats(top)
    stats.sort_stats("cumulative").print_stats(top)
    print(f"\n### cProfile of {updates} updates of {name!r} ({1e3 * wall / updates:.2f} ms/update "
          "under the profiler)\n")  # fmt: skip
    print("\n".join(line for line in stream.getvalue().splitlines() if line.strip()))
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CPU]) as tp:
        run(updates)
    print(f"\n### torch.profiler of {updates} updates of {name!r} (ops by self CPU time)\n")
    print(tp.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipes", nargs="+", choices=RECIPES, default=list(RECIPES))
    parser.add_argument("--updates", type=int, default=100, help="updates per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per variant (best)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed updates per variant")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=0, help="0: the recipe's 200")
    parser.add_argument("--check", action="store_true", help="check plain vs recipe, no timing")
    parser.add_argument("--check-steps", type=int, default=3)
    parser.add_argument("--profile", type=int, default=0, help="profile N updates (no timing)")
    parser.add_argument("--profile-variants", nargs="+", default=[BASELINE])
    parser.add_argument("--profile-top", type=int, default=25)
    parser.add_argument("--no-compile", action="store_true", help="skip MBOLD's compiled variant")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="seconds: 20 episodes, --check of 2 updates, then 2 timed updates, no compile",
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.episodes, args.updates, args.repeats, args.warmup = 20, 2, 1, 1
        args.check_steps, args.no_compile = 2, True
    torch.set_num_threads(args.threads)
    print(f"CPU: {cpu_model()} ({os.cpu_count()} logical cores)")
    print(
        f"torch {torch.__version__}, torchrl {torchrl.__version__}, tensordict "
        f"{tensordict.__version__}, python {platform.python_version()}; torch threads "
        f"{torch.get_num_threads()} (interop {torch.get_num_interop_threads()})"
    )
    if not args.check and not args.profile:
        print(f"timing: {args.updates} updates per timing, best of {args.repeats}, interleaved, "
              f"{args.warmup} warm-up updates")  # fmt: skip
    for name in args.recipes:
        recipe = BUILDERS[name](args)
        print(f"\n## {recipe.name}\n\n{recipe.settings}\n")
        if args.check or args.smoke:
            for line in recipe.check(args.check_steps):
                print("  " + line)
            print(
                f"check passed: plain torch computes the recipe's losses (rtol {LOSS_RTOL}) at "
                f"{args.check_steps} consecutive updates from the same parameters and batches"
            )
            if args.check:
                continue
        if args.profile:
            for variant in args.profile_variants:
                profile(recipe, variant, args.profile, args.profile_top)
            continue
        seconds = time_variants(recipe.variants, args.updates, args.repeats, args.warmup)
        print_table(recipe, seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
