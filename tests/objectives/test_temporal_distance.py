"""TemporalDistanceLoss: MBOLD's temporal-distance regression baseline (appendix C.2)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage

from torchrl_goalplan.data import FutureUniformGoals, GoalRelabelReplayBuffer
from torchrl_goalplan.objectives.temporal_distance import TemporalDistanceLoss


class PairMLP(nn.Module):
    def __init__(self, obs_dim=3, goal_dim=2, hidden=16):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + goal_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, s, g):
        return self.net(torch.cat([s, g], -1))


def make_loss(
    obs_key="observation", goal_key="desired_goal", out_key="distance", device="cpu", **kw
):
    torch.manual_seed(0)
    net = TensorDictModule(PairMLP(), [obs_key, goal_key], [out_key]).to(device)
    return TemporalDistanceLoss(net, **kw).to(device)


def make_batch(n=8, offsets=None):
    g = torch.Generator().manual_seed(0)
    if offsets is None:
        offsets = torch.randint(-1, 20, (n,), generator=g)
    return TensorDict(
        observation=torch.randn(n, 3, generator=g),
        desired_goal=torch.randn(n, 2, generator=g),
        goal_info=TensorDict(offset=offsets, batch_size=[n]),
        batch_size=[n],
    )


def test_loss_value_clips_at_maxdist_and_masks_negatives():
    loss = make_loss(maxdist=10)
    offsets = torch.tensor([1, 4, 12, -1, 30, -1])
    td = make_batch(6, offsets)
    with torch.no_grad():
        pred = loss.distance(td)
        out = loss(td)
    target = torch.tensor([1.0, 4.0, 10.0, 10.0])
    expected = (pred[[0, 1, 2, 4]] - target).pow(2).mean()
    torch.testing.assert_close(out["loss_distance"], expected)
    torch.testing.assert_close(out["valid_fraction"], torch.tensor(4 / 6))
    torch.testing.assert_close(out["target_mean"], target.mean())


def test_keys_configurable_and_unknown_or_missing_keys_raise():
    loss = make_loss(obs_key="s", goal_key="g", out_key="d")
    loss.set_keys(offset="steps", distance="d", observation="s", desired_goal="g")
    td = TensorDict(
        s=torch.randn(4, 3), g=torch.randn(4, 2), steps=torch.tensor([1, 2, 3, 4]), batch_size=[4]
    )
    assert torch.isfinite(loss(td)["loss_distance"])
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    with pytest.raises(KeyError, match="offset"):
        loss(td.exclude("steps"))
    with pytest.raises(KeyError, match="g"):
        loss.distance(td.exclude("g"))
    with pytest.raises(ValueError, match="maxdist"):
        make_loss(maxdist=0)


def test_gradients_reach_only_the_network_and_input_is_unchanged(device, on_device):
    loss = make_loss(device=device)
    td = make_batch().to(device)
    before = td.clone()
    loss(td)["loss_distance"].backward()
    grads = [p.grad for p in loss.distance_network_params.values(True, True)]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    on_device(*grads)
    assert (td == before).all()
    assert set(td.keys(True, True)) == set(before.keys(True, True))


def test_state_dict_round_trip():
    a, b = make_loss(), make_loss()
    with torch.no_grad():
        for p in b.distance_network_params.values(True, True):
            p.add_(1.0)
    td = make_batch()
    assert not torch.allclose(a.distance(td), b.distance(td))
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(a.distance(td), b.distance(td))


def test_learns_clipped_offsets_from_the_goal_buffer():
    # a 1-d chain walked at +1 per step: s_t = t, the goal is a later state; the regressed
    # distance approaches min(t_g - t, maxdist)
    torch.manual_seed(0)
    n_ep, length = 8, 20
    t = torch.arange(length, dtype=torch.float32).repeat(n_ep)
    data = TensorDict(
        {
            "observation": t[:, None] / length,
            "achieved_goal": t[:, None] / length,
            "desired_goal": torch.zeros(n_ep * length, 1),
            "episode": torch.arange(n_ep).repeat_interleave(length),
            "next": {
                "observation": (t[:, None] + 1) / length,
                "achieved_goal": (t[:, None] + 1) / length,
                "done": (t[:, None] == length - 1),
            },
        },
        [n_ep * length],
    )
    rb = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0}, storage=LazyTensorStorage(data.shape[0]), batch_size=64
    )
    rb.extend(data)
    torch.manual_seed(0)
    net = TensorDictModule(PairMLP(1, 1, 64), ["observation", "desired_goal"], ["distance"])
    loss = TemporalDistanceLoss(net, maxdist=5)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(400):
        out = loss(rb.sample())
        opt.zero_grad()
        out["loss_distance"].backward()
        opt.step()
    probe = TensorDict(
        observation=torch.full((3, 1), 5.0 / length),
        desired_goal=torch.tensor([[7.0], [8.0], [15.0]]) / length,
        batch_size=[3],
    )
    with torch.no_grad():
        d = loss.distance(probe)
    # offsets 2, 3 and 10 (clipped to 5)
    torch.testing.assert_close(d, torch.tensor([2.0, 3.0, 5.0]), atol=0.6, rtol=0)
