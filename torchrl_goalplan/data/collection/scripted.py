"""Noisy scripted experts for Fetch reach and push.

Random data is nearly empty for FetchPush (the block moves in ~2% of random episodes, see
``shared/notes/metaworld-random-data.md``), and the GOPlan paper (Wang et al. 2023) used
WGCSL's datasets collected by trained agents. These controllers give a cheap substitute: a
proportional controller toward the goal (reach) or a move-behind / descend / push controller
(push), with Gaussian action noise and an optional fraction of uniformly random actions.
They are stateless, so they batch over any leading dims and need no ``"is_init"``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["FetchScriptedExpert"]

# Fetch observation layout: grip_pos 0:3, object_pos 3:6 (object tasks).
_SUPPORTED = ("FetchReach-v4", "FetchPush-v4")


class FetchScriptedExpert(TensorDictModuleBase):
    """Scripted (optionally noisy) expert for ``FetchReach-v4`` and ``FetchPush-v4``.

    Reach: move the gripper straight to the goal. Push: with ``d`` the unit vector from the
    block to the goal (in the table plane), go to the point ``behind_dist`` behind the block
    (``block - behind_dist * d``) at ``hover`` height above it, descend to table height, then
    push along ``d`` until the block is at the goal; a gripper that is low but not behind the
    block first rises vertically, so that it never sweeps the block away on its way.

    Actions are ``clip(gain * (target - gripper), -1, 1)`` (Fetch moves 5 cm per unit action),
    then ``+ N(0, noise_std^2)`` and, with probability ``epsilon`` per step, replaced by a
    uniform random action; finally clipped to ``[-1, 1]``.

    Args:
        task: ``"FetchReach-v4"`` or ``"FetchPush-v4"``.
        noise_std: std of the Gaussian noise added to every action dimension.
        epsilon: probability of a uniformly random action.
        gain: proportional gain (per metre).
        behind_dist: push: distance behind the block's centre to approach, metres.
        hover: push: height above the block for the approach, metres.
        generator: optional ``torch.Generator`` for reproducible noise.

    Raises:
        ValueError: unsupported task or negative noise.

    Examples:
        >>> from torchrl_goalplan.envs import make_env
        >>> env = make_env("FetchReach-v4", seed=0)
        >>> policy = FetchScriptedExpert("FetchReach-v4")
        >>> td = env.rollout(50, policy=policy)
        >>> bool(td["next", "success"][-1])
        True
    """

    def __init__(
        self,
        task: str = "FetchPush-v4",
        *,
        noise_std: float = 0.0,
        epsilon: float = 0.0,
        gain: float = 10.0,
        behind_dist: float = 0.06,
        hover: float = 0.08,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if task not in _SUPPORTED:
            raise ValueError(f"FetchScriptedExpert supports {_SUPPORTED}, got {task!r}")
        if noise_std < 0 or not 0 <= epsilon <= 1:
            raise ValueError(
                f"need noise_std >= 0 and 0 <= epsilon <= 1, got {noise_std}, {epsilon}"
            )
        self.task = task
        self.noise_std = float(noise_std)
        self.epsilon = float(epsilon)
        self.gain = float(gain)
        self.behind_dist = float(behind_dist)
        self.hover = float(hover)
        self.generator = generator
        self.in_keys = ["observation", "achieved_goal", "desired_goal"]
        self.out_keys = ["action"]

    def _target(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        grip = obs[..., 0:3]
        if self.task == "FetchReach-v4":
            return goal
        block = obs[..., 3:6]
        to_goal = goal[..., :2] - block[..., :2]
        dist = torch.linalg.vector_norm(to_goal, dim=-1, keepdim=True)
        d = to_goal / dist.clamp_min(1e-6)
        rel = block[..., :2] - grip[..., :2]
        along = (rel * d).sum(-1, keepdim=True)
        lateral = torch.linalg.vector_norm(rel - along * d, dim=-1, keepdim=True)
        low = grip[..., 2:3] < block[..., 2:3] + 0.02
        pushing = (along > 0.01) & (along < self.behind_dist + 0.03) & (lateral < 0.02) & low
        behind = block[..., :2] - self.behind_dist * d
        at_behind = torch.linalg.vector_norm(grip[..., :2] - behind, dim=-1, keepdim=True) < 0.015
        table_z = block[..., 2:3]
        hover_z = table_z + self.hover
        high = grip[..., 2:3] > hover_z - 0.02
        # (default) approach: behind the block, at hover height
        xy = behind
        z = hover_z
        # rise vertically first when too low and not yet behind the block
        rise = ~high & ~at_behind & ~pushing
        xy = torch.where(rise, grip[..., :2], xy)
        # descend once above the behind point
        z = torch.where(at_behind & ~pushing, table_z, z)
        # push: move so that the block would end at the goal
        xy = torch.where(pushing, goal[..., :2] - along * d, xy)
        z = torch.where(pushing, table_z, z)
        target = torch.cat([xy, z], dim=-1)
        done = dist < 0.01
        return torch.where(done, grip, target)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``"action"`` (``(*batch, 4)``, in ``[-1, 1]``) into ``tensordict``."""
        obs = tensordict.get("observation")
        goal = tensordict.get("desired_goal").to(obs.dtype)
        grip = obs[..., 0:3]
        delta = self.gain * (self._target(obs, goal) - grip)
        action = torch.cat([delta, torch.zeros_like(delta[..., :1])], dim=-1).clamp(-1.0, 1.0)
        if self.noise_std > 0:
            noise = torch.randn(
                action.shape, generator=self.generator, dtype=action.dtype, device=action.device
            )
            action = action + self.noise_std * noise
        if self.epsilon > 0:
            shape = action.shape[:-1] + (1,)
            u = torch.rand(
                shape, generator=self.generator, dtype=action.dtype, device=action.device
            )
            rand = torch.rand(
                action.shape, generator=self.generator, dtype=action.dtype, device=action.device
            )
            action = torch.where(u < self.epsilon, 2.0 * rand - 1.0, action)
        tensordict.set("action", action.clamp(-1.0, 1.0))
        return tensordict
