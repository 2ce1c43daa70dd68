"""The package's one input standardiser (``modules.input_norm.Standardize``) and its users.

Each user's statistics must stay bit for bit what its former code computed (so that every
recipe's numbers hold), and checkpoints saved under the former buffer names must still load.
"""

from __future__ import annotations

import pytest
import torch

from torchrl_goalplan.modules import GCStateActor, GoalValue, Standardize, StandardizedInputs
from torchrl_goalplan.modules.input_norm import upgrade_legacy_keys
from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.recipes.tap.data import fit_statistics, standardizer


def _data(seed: int, n: int = 500, d: int = 6) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g) * torch.rand(d, generator=g) * 5 + 3
    x[:, 1] = 2.5  # a constant dimension: the small-scale rules differ there
    return x


def _mbold_rule(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    std = x.std(0)
    return x.mean(0), torch.where(std > 1e-6, std, torch.ones_like(std))


@pytest.mark.parametrize("seed", range(5))
def test_each_user_keeps_its_former_statistics_bit_for_bit(seed):
    x, g = _data(seed), _data(seed + 100, d=3)
    # MBOLD's flat-state networks: unbiased std, 1 where below 1e-6
    net = StandardizedInputs(GCStateActor(9, 3, 2, num_cells=(8,)), x, g, relative=True)
    for norm, data in ((net.observation_norm, x), (net.goal_norm, g)):
        loc, scale = _mbold_rule(data)
        assert torch.equal(norm.loc, loc) and torch.equal(norm.scale, scale)
    # MBOLD's state predictor: the same rule for inputs, differences and residuals
    pred = ResidualStatePredictor(6, 2, num_cells=(8,), difference_indices=([0, 2], [3, 4]))
    nxt = x + 0.1 * _data(seed + 200)
    pred.fit_normalization(x, nxt)
    loc, scale = _mbold_rule(x)
    assert torch.equal(pred.observation_norm.loc, loc)
    assert torch.equal(pred.observation_norm.scale, scale)
    dloc, dscale = _mbold_rule(x[:, [0, 2]] - x[:, [3, 4]])
    assert torch.equal(pred.difference_norm.loc, dloc)
    assert torch.equal(pred.difference_norm.scale, dscale)
    assert torch.equal(pred.delta_norm.scale, _mbold_rule(nxt - x)[1])
    assert torch.equal(pred.delta_norm.loc, torch.zeros(6))
    # GOPlan's networks: population variance plus the noise floor, at least eps
    value = GoalValue(6, 3, num_cells=(8,))
    value.fit_normalization(x, g)
    norm = value.module.observation_norm
    assert torch.equal(norm.loc, x.mean(0))
    assert torch.equal(norm.scale, (x.var(0, unbiased=False) + 0.05**2).sqrt().clamp_min(1e-6))
    # TAP: unbiased std clamped at 1e-6
    stats = fit_statistics({"obs": x})
    assert torch.equal(stats["obs_mean"], x.mean(0))
    assert torch.equal(stats["obs_std"], x.std(0).clamp_min(1e-6))
    assert stats["obs_std"][1] == 1e-6 and pred.observation_norm.scale[1] == 1.0


def test_checkpoints_with_former_buffer_names_still_load():
    x, g = _data(0), _data(1, d=3)
    net = StandardizedInputs(GCStateActor(9, 3, 2, num_cells=(8,)), x, g, relative=True)
    legacy = {
        k.replace("observation_norm.loc", "obs_loc")
        .replace("observation_norm.scale", "obs_scale")
        .replace("goal_norm.loc", "goal_loc")
        .replace("goal_norm.scale", "goal_scale"): v
        for k, v in net.state_dict().items()
    }
    assert "obs_loc" in legacy and "observation_norm.loc" not in legacy
    fresh = StandardizedInputs(GCStateActor(9, 3, 2, num_cells=(8,)), x * 0, g * 0, relative=True)
    fresh.load_state_dict(legacy)
    assert torch.equal(fresh(x[:7], g[:7]), net(x[:7], g[:7]))

    pred = ResidualStatePredictor(6, 2, num_cells=(8,), difference_indices=([0], [3]))
    pred.fit_normalization(x, x + 0.1)
    torch.nn.init.normal_(pred.net[-1].weight)
    names = {
        "observation_norm.loc": "obs_loc",
        "observation_norm.scale": "obs_scale",
        "difference_norm.loc": "diff_loc",
        "difference_norm.scale": "diff_scale",
        "delta_norm.scale": "delta_scale",
    }
    legacy = {names.get(k, k): v for k, v in pred.state_dict().items() if k != "delta_norm.loc"}
    other = ResidualStatePredictor(6, 2, num_cells=(8,), difference_indices=([0], [3]))
    other.delta_norm.loc.fill_(7.0)  # the migration sets the residual's loc back to 0
    other.load_state_dict(legacy)
    actions = torch.rand(7, 4, 2)
    assert torch.equal(other(x[:7], actions), pred(x[:7], actions))
    assert torch.equal(other.delta_norm.loc, torch.zeros(6))


def test_former_keys_inside_a_torchrl_loss_are_upgraded():
    """A loss module keeps its networks' buffers under ``<net>_params.module...``."""
    x = _data(0)
    saved = {
        "actor_network_params.module.obs_loc": x.mean(0),
        "actor_network_params.module.delta_scale": torch.ones(6),
        "actor_network_params.module.weight": torch.ones(2),
        "other.obs_loc": torch.ones(6),  # no new name expected there: left alone
    }
    expected = {
        "actor_network_params.module.observation_norm.loc",
        "actor_network_params.module.delta_norm.scale",
        "actor_network_params.module.delta_norm.loc",
        "actor_network_params.module.weight",
    }
    upgrade_legacy_keys(saved, expected)
    assert set(saved) == expected | {"other.obs_loc"}
    assert torch.equal(saved["actor_network_params.module.observation_norm.loc"], x.mean(0))
    assert torch.equal(saved["actor_network_params.module.delta_norm.loc"], torch.zeros(6))


def test_standardize_rules_and_refusals():
    data = torch.tensor([[0.0, 5.0], [2.0, 5.0]])
    clamp, one = Standardize(2), Standardize(2, small_scale="one")
    clamp.fit(data)
    one.fit(data)
    assert torch.equal(clamp.scale, torch.tensor([1.0, 1e-6])) and one.scale.tolist() == [1.0, 1.0]
    torch.testing.assert_close(one.inverse(one(data)), data)
    scale_only = Standardize(2)
    scale_only.fit(data, center=False)
    assert scale_only.loc.tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="small_scale"):
        Standardize(2, small_scale="zero")
    with pytest.raises(ValueError, match="eps"):
        Standardize(2, eps=0.0)
    with pytest.raises(ValueError, match="last dimension"):
        clamp.fit(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="noise_std"):
        clamp.fit(data, -1.0)
    with pytest.raises(KeyError, match="goal"):
        standardizer({"obs_mean": torch.zeros(2), "obs_std": torch.ones(2)}, "goal")
