"""GOPlan's goal-conditioned value V(s, g) and its TD loss (Eq. 6): TorchRL-style invariants."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from torchrl_goalplan.modules.goal_value import GoalValue, Standardize
from torchrl_goalplan.objectives.goal_value import GoalValueLoss

OBS, GOAL, B = 4, 2, 8


def make_batch(b: int = B, reward: torch.Tensor | None = None, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    if reward is None:
        reward = (torch.rand(b, 1, generator=g) > 0.5).float()
    return TensorDict(
        {
            "observation": torch.randn(b, OBS, generator=g),
            "desired_goal": torch.randn(b, GOAL, generator=g),
            "action": torch.randn(b, 3, generator=g),
            "next": {
                "observation": torch.randn(b, OBS, generator=g),
                "desired_goal": torch.randn(b, GOAL, generator=g),
                "reward": reward,
            },
        },
        [b],
    )


def make_loss(device: str = "cpu", **kwargs) -> GoalValueLoss:
    torch.manual_seed(0)
    value = GoalValue(OBS, GOAL, num_cells=(16, 16)).to(device)
    loss = GoalValueLoss(value, **kwargs).to(device)
    SoftUpdate(loss, tau=0.005)
    return loss


def perturb_target(loss: GoalValueLoss) -> None:
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(torch.randn_like(p))


def test_standardize_fit_noise_floor():
    norm = Standardize(2)
    norm.fit(torch.tensor([[1.0, 5.0], [3.0, 5.0]]), noise_std=0.05)
    torch.testing.assert_close(norm.loc, torch.tensor([2.0, 5.0]))
    torch.testing.assert_close(norm.scale, torch.tensor([(1 + 0.05**2) ** 0.5, 0.05]))


def test_target_is_one_when_reward_is_one():
    loss = make_loss()
    perturb_target(loss)
    td = make_batch(reward=torch.ones(B, 1))
    torch.testing.assert_close(loss.value_target(td), torch.ones(B, 1))


def test_target_bootstraps_target_network_with_root_goal():
    loss = make_loss()
    perturb_target(loss)
    td = make_batch(reward=torch.zeros(B, 1))
    net = loss.get_stateful_net("value_network")
    loss.target_value_network_params.to_module(net, preserve_module_state=False)
    with torch.no_grad():
        # the transition's goal is the root goal, not whatever sits in ("next", "desired_goal")
        expected = 0.98 * net.module(td["next", "observation"], td["desired_goal"])
    torch.testing.assert_close(loss.value_target(td), expected)
    # mixed rewards: y = r + (1 - r) gamma V'
    td2 = make_batch(reward=torch.tensor([[1.0], [0.0]] * (B // 2)))
    with torch.no_grad():
        v_next = net.module(td2["next", "observation"], td2["desired_goal"])
    r = td2["next", "reward"]
    torch.testing.assert_close(loss.value_target(td2), r + (1 - r) * 0.98 * v_next)


def test_paper_form_keeps_bootstrapping():
    loss = make_loss(stop_bootstrap_on_success=False, gamma=0.5)
    td = make_batch(reward=torch.ones(B, 1))
    net = loss.get_stateful_net("value_network")
    loss.target_value_network_params.to_module(net, preserve_module_state=False)
    with torch.no_grad():
        expected = 1.0 + 0.5 * net.module(td["next", "observation"], td["desired_goal"])
    torch.testing.assert_close(loss.value_target(td), expected)


def test_loss_value_is_mse_to_target():
    loss = make_loss()
    td = make_batch()
    out = loss(td)
    with torch.no_grad():
        v = loss.value_network.module(td["observation"], td["desired_goal"])
    expected = (v - loss.value_target(td)).pow(2).mean()
    torch.testing.assert_close(out["loss_value"].detach(), expected)
    assert set(out.keys()) == set(loss.out_keys)


def test_gradients_only_to_value_network_not_target(device, on_device):
    loss = make_loss(device)
    loss(make_batch().to(device))["loss_value"].backward()
    for p in loss.value_network_params.values(True, True):
        if isinstance(p, torch.nn.Parameter):
            assert p.grad is not None and p.grad.abs().sum() > 0
            on_device(p, p.grad)
    for p in loss.target_value_network_params.values(True, True):
        assert not p.requires_grad and p.grad is None


def test_soft_update_moves_target():
    loss = make_loss()
    updater = SoftUpdate(loss, tau=0.005)
    src = loss.value_network_params.get(("module", "mlp", "0", "weight"))
    tgt = loss.target_value_network_params.get(("module", "mlp", "0", "weight"))
    old_target = tgt.detach().clone()
    with torch.no_grad():
        src.add_(1.0)
    updater.step()
    torch.testing.assert_close(tgt, 0.995 * old_target + 0.005 * src.detach())


def test_keys_configurable_and_unknown_raise():
    loss = make_loss()
    td = make_batch(reward=torch.ones(B, 1))
    td["next", "my_reward"] = torch.zeros(B, 1)
    loss.set_keys(reward=("next", "my_reward"))
    assert not torch.allclose(loss.value_target(td), torch.ones(B, 1))
    assert ("next", "my_reward") in loss.in_keys
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_input_tensordict_unchanged():
    loss = make_loss()
    td = make_batch()
    before = td.clone()
    loss(td)
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    assert (td == before).all()


def test_state_dict_round_trip():
    loss = make_loss()
    perturb_target(loss)
    torch.manual_seed(1)
    other = GoalValueLoss(GoalValue(OBS, GOAL, num_cells=(16, 16)))
    SoftUpdate(other, tau=0.005)
    other.load_state_dict(loss.state_dict())
    td = make_batch()
    torch.testing.assert_close(other(td)["loss_value"], loss(td)["loss_value"])
    torch.testing.assert_close(other.value_target(td), loss.value_target(td))
