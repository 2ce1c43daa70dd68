"""Invariants of ResidualStatePredictor and MultiStepPredictionLoss."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from torchrl_goalplan.modules.state_predictor import ResidualStatePredictor
from torchrl_goalplan.objectives.prediction import MultiStepPredictionLoss


def _windows(b=6, h=4, d=3, a=2):
    return TensorDict(
        {
            "observation": torch.randn(b, h + 1, d),
            "action": torch.rand(b, h + 1, a) * 2 - 1,
            "episode": torch.zeros(b, h + 1, dtype=torch.long),
        },
        [b, h + 1],
    )


def test_shapes_and_zero_init():
    model = ResidualStatePredictor(3, 2, num_cells=(16, 16))
    obs, act = torch.randn(5, 3), torch.randn(5, 7, 2)
    pred = model(obs, act)
    assert pred.shape == (5, 7, 3)
    # last layer starts at zero: an untrained model predicts s' = s
    torch.testing.assert_close(pred, obs[:, None].expand(5, 7, 3))
    # leading batch dims
    assert model(torch.randn(2, 4, 3), torch.randn(2, 4, 6, 2)).shape == (2, 4, 6, 3)
    with pytest.raises(ValueError):
        model(torch.randn(5, 3), torch.randn(4, 7, 2))


def test_autoregressive_consistency_and_causality(device, on_device, tol):
    torch.manual_seed(0)
    model = ResidualStatePredictor(3, 2, num_cells=(16,))
    torch.nn.init.normal_(model.net[-1].weight, std=0.3)
    model.to(device)
    model.fit_normalization((torch.randn(50, 3) * 2 + 1).to(device), torch.randn(50, 3).to(device))
    on_device(model.observation_norm.loc, model.observation_norm.scale, model.delta_norm.scale)
    obs, act = torch.randn(4, 3).to(device), torch.randn(4, 5, 2).to(device)
    pred = model(obs, act)
    on_device(pred)
    state = obs
    for k in range(5):
        step = model.step(state, act[:, k])
        # residual form with the fitted scales
        x = torch.cat([model.observation_norm(state), act[:, k]], -1)
        torch.testing.assert_close(step, state + model.delta_norm.scale * model.net(x), **tol)
        torch.testing.assert_close(pred[:, k], step, **tol)
        state = step
    # prediction k depends on actions[:, :k + 1] only
    act2 = act.clone()
    act2[:, 3:] = 0.0
    torch.testing.assert_close(model(obs, act2)[:, :3], pred[:, :3], **tol)


def test_fit_normalization_constant_dims():
    model = ResidualStatePredictor(3, 1, num_cells=(4,))
    obs = torch.randn(20, 3)
    obs[:, 1] = 5.0
    model.fit_normalization(obs, obs)
    assert model.observation_norm.scale[1] == 1.0 and model.observation_norm.loc[1] == 5.0
    assert torch.all(model.delta_norm.scale == 1.0)  # zero residual everywhere
    assert "observation_norm.scale" in model.state_dict()


def test_loss_outputs_gradients_and_input_unchanged(device, on_device, tol):
    torch.manual_seed(0)
    model = ResidualStatePredictor(3, 2, num_cells=(16,))
    other = torch.nn.Linear(2, 2)
    loss = MultiStepPredictionLoss(model.to(device)).to(device)
    td = _windows().to(device)
    before = td.clone()
    out = loss(td)
    on_device(out)
    assert set(out.keys()) == {"loss_prediction", "error_per_step", "error_last", "valid_fraction"}
    assert out["error_per_step"].shape == (4,) and not out["error_per_step"].requires_grad
    # Eq. 1 by hand: (1/h) sum_k ||s_hat_k - s_k||^2, batch mean
    pred = model(td["observation"][:, 0], td["action"][:, :-1])
    manual = (pred - td["observation"][:, 1:]).pow(2).sum(-1).mean()
    torch.testing.assert_close(out["loss_prediction"], manual, **tol)
    out["loss_prediction"].backward()
    assert all(p.grad is not None for p in model.parameters())
    on_device(*(p.grad for p in model.parameters()))
    assert other.weight.grad is None
    assert (td == before).all()
    assert set(td.keys(True, True)) == set(before.keys(True, True))


def test_loss_flat_batch_keys_and_mask():
    model = ResidualStatePredictor(3, 2, num_cells=(8,))
    td = _windows()
    loss = MultiStepPredictionLoss(model, horizon=4)
    torch.testing.assert_close(loss(td.reshape(-1))["loss_prediction"], loss(td)["loss_prediction"])
    with pytest.raises(ValueError):
        MultiStepPredictionLoss(model)(td.reshape(-1))
    with pytest.raises(ValueError):
        loss(td[:, :3])
    # windows crossing an episode end are masked
    td["episode"][0, 3:] = 1
    out = MultiStepPredictionLoss(model)(td)
    assert out["valid_fraction"] == pytest.approx(1 - 2 / 24)
    # renamed keys
    renamed = td.rename_key_("observation", "state")
    loss2 = MultiStepPredictionLoss(model)
    loss2.set_keys(observation="state")
    assert torch.isfinite(loss2(renamed)["loss_prediction"])
    with pytest.raises(ValueError):
        loss2.set_keys(not_a_key="x")


def test_learns_linear_system_from_slice_sampler():
    """s' = A s + B a: the loss on SliceSampler windows falls by >10x in 300 steps."""
    torch.manual_seed(0)
    d, a, h, n_eps, T = 4, 2, 5, 40, 20
    A = torch.eye(d) + 0.05 * torch.randn(d, d)
    B = 0.1 * torch.randn(d, a)
    obs = torch.zeros(n_eps, T, d)
    act = torch.rand(n_eps, T, a) * 2 - 1
    obs[:, 0] = torch.randn(n_eps, d)
    for t in range(T - 1):
        obs[:, t + 1] = obs[:, t] @ A.T + act[:, t] @ B.T
    data = TensorDict(
        {
            "observation": obs.reshape(-1, d),
            "action": act.reshape(-1, a),
            "episode": torch.arange(n_eps).repeat_interleave(T),
        },
        [n_eps * T],
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n_eps * T),
        sampler=SliceSampler(slice_len=h + 1, traj_key="episode", strict_length=True),
        batch_size=32 * (h + 1),
    )
    rb.extend(data)
    model = ResidualStatePredictor(d, a, num_cells=(64, 64))
    model.fit_normalization(data["observation"][:-1], data["observation"][1:])
    loss = MultiStepPredictionLoss(model, horizon=h)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    fixed = rb.sample()
    first = float(loss(fixed)["loss_prediction"].detach())
    for _ in range(300):
        out = loss(rb.sample())
        opt.zero_grad()
        out["loss_prediction"].backward()
        opt.step()
    last = loss(fixed)
    assert float(last["loss_prediction"].detach()) < first / 10
    assert float(last["valid_fraction"]) == 1.0


def test_difference_features():
    model = ResidualStatePredictor(4, 1, num_cells=(8,), difference_indices=([0, 1], [2, 3]))
    assert model.net[0].in_features == 4 + 2 + 1
    obs = torch.randn(30, 4)
    model.fit_normalization(obs, obs + 0.01)
    diff = obs[:, :2] - obs[:, 2:]
    torch.testing.assert_close(model.difference_norm.loc, diff.mean(0))
    torch.testing.assert_close(model.difference_norm.scale, diff.std(0))
    assert model(obs[:3], torch.zeros(3, 5, 1)).shape == (3, 5, 4)
    with pytest.raises(ValueError):
        ResidualStatePredictor(4, 1, difference_indices=([0], [1, 2]))
    with pytest.raises(ValueError):
        ResidualStatePredictor(4, 1, difference_indices=([0], [4]))


@pytest.mark.parametrize("diff", [False, True])
def test_planning_rollout_without_grad_equals_the_stepwise_rollout(diff, device, on_device, tol):
    # without gradients forward() folds the normalisation, the difference features and the
    # output scale into the weights; the result must equal the step-by-step rollout
    torch.manual_seed(0)
    kwargs = {"difference_indices": ([0, 1], [2, 3])} if diff else {}
    model = ResidualStatePredictor(5, 2, num_cells=(16, 12), **kwargs).to(device)
    torch.nn.init.normal_(model.net[-1].weight, std=0.3)
    obs = (torch.randn(200, 5) * 3 + 1).to(device)
    model.fit_normalization(obs, obs + 0.1 * torch.randn_like(obs))
    x, act = obs[:6].reshape(2, 3, 5), torch.rand(2, 3, 7, 2, device=device) * 2 - 1
    stepwise = model(x, act)  # gradients on: the step-by-step path
    assert stepwise.requires_grad
    with torch.no_grad():
        folded = model(x, act)
    on_device(folded)
    assert folded.shape == (2, 3, 7, 5) and not folded.requires_grad
    torch.testing.assert_close(folded, stepwise.detach(), **tol)
    state = x
    for k in range(7):  # and each entry is the k-th step
        state = model.step(state, act[..., k, :])
        torch.testing.assert_close(folded[..., k, :], state.detach(), **tol)


class _Copy(torch.nn.Module):
    """A predictor that ignores its actions: every prediction is the first state."""

    def __init__(self) -> None:
        super().__init__()
        self.bias = torch.nn.Parameter(torch.zeros(()))

    def forward(self, obs, actions):
        return (obs + self.bias).unsqueeze(-2).expand(*obs.shape[:-1], actions.shape[-2], -1)


def test_change_weight_weights_the_entries_that_changed_since_the_first_state():
    td = _windows(b=5, h=3, d=4)
    obs = td["observation"]
    obs[:, :, 2:] = obs[:, :1, 2:]  # dimensions 2 and 3 never change within a window
    model = ResidualStatePredictor(4, 2, num_cells=(8,))
    plain = MultiStepPredictionLoss(model)
    weighted = MultiStepPredictionLoss(model, change_weight=9.0)
    with torch.no_grad():
        pred = model(obs[:, 0], td["action"][:, :-1])
    sq = (pred - obs[:, 1:]).pow(2)
    torch.testing.assert_close(plain(td)["loss_prediction"], sq.sum(-1).mean())
    weights = torch.tensor([10.0, 10.0, 1.0, 1.0])  # 1 + 9 where the state changed
    torch.testing.assert_close(weighted(td)["loss_prediction"], (sq * weights).sum(-1).mean())
    # a threshold above every change: no entry counts as changed, Eq. 1 again
    high = MultiStepPredictionLoss(model, change_weight=9.0, change_threshold=1e6)
    torch.testing.assert_close(high(td)["loss_prediction"], plain(td)["loss_prediction"])
    with pytest.raises(ValueError, match="change_weight and change_threshold must be >= 0"):
        MultiStepPredictionLoss(model, change_weight=-1.0)


def test_action_sensitivity_is_zero_for_a_model_that_ignores_its_actions():
    td = _windows(b=6, h=4, d=3)
    first, last = td["observation"][:, 0], td["observation"][:, -1]
    copy = MultiStepPredictionLoss(_Copy()).action_sensitivity(td)
    assert copy["action_effect_last"] == 0
    torch.testing.assert_close(copy["true_change_last"], (last - first).abs().mean())
    torch.manual_seed(0)
    model = ResidualStatePredictor(3, 2, num_cells=(16,))
    torch.nn.init.normal_(model.net[-1].weight)  # out of the zero init: the actions matter
    acting = MultiStepPredictionLoss(model).action_sensitivity(td)
    assert acting["action_effect_last"] > 1e-3
    flat = MultiStepPredictionLoss(model, horizon=4).action_sensitivity(td.reshape(-1))
    torch.testing.assert_close(flat["action_effect_last"], acting["action_effect_last"])
    with pytest.raises(ValueError, match="at least 2 windows"):
        MultiStepPredictionLoss(model).action_sensitivity(td[:1])
