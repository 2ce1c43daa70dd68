"""GOPlan's residual dynamics ensemble (Eqs. 3, 4) and its loss."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.modules.dynamics_ensemble import DynamicsEnsemble
from torchrl_goalplan.objectives.dynamics import DynamicsEnsembleLoss

OBS, ACT, N, B = 3, 2, 4, 16


def make_model(seed: int = 0, **kwargs) -> DynamicsEnsemble:
    torch.manual_seed(seed)
    kwargs.setdefault("num_members", N)
    kwargs.setdefault("num_cells", (16, 16))
    return DynamicsEnsemble(OBS, ACT, **kwargs)


def make_batch(b: int = B, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, OBS, generator=g),
            "action": torch.rand(b, ACT, generator=g) * 2 - 1,
            "next": {"observation": torch.randn(b, OBS, generator=g)},
        },
        [b],
    )


def layer_grads(model: DynamicsEnsemble) -> list[torch.Tensor]:
    return [p.grad for p in model.parameters() if p.requires_grad]


# ---------------------------------------------------------------------------- module
def test_members_are_independent(device, on_device):
    model = make_model().to(device)
    td = make_batch().to(device)
    preds = model.predict_all(td["observation"], td["action"])
    on_device(preds)
    assert preds.shape == (N, B, OBS)
    for i in range(N):
        for j in range(i + 1, N):
            assert not torch.allclose(preds[i], preds[j])
    for i in range(N):
        model.zero_grad()
        model.predict_all(td["observation"], td["action"])[i].pow(2).sum().backward()
        on_device(*layer_grads(model))
        for grad in layer_grads(model):
            assert grad[i].abs().sum() > 0
            others = torch.cat([grad[:i], grad[i + 1 :]])
            assert others.abs().sum() == 0


def test_batch_dims_and_residual_form():
    model = make_model()
    with torch.no_grad():
        last = model.net.layers[-1]
        last.weight.zero_()
        last.bias.zero_()
    s, a = torch.randn(2, 5, OBS), torch.rand(2, 5, ACT)
    torch.testing.assert_close(model.predict_all(s, a), s.expand(N, 2, 5, OBS))
    torch.testing.assert_close(model.predict_mean(s, a), s)  # f = 0: s' = s
    # fitted residual statistics: f = 0 predicts the mean residual in raw units
    s_data = torch.randn(100, OBS)
    model.fit_normalization(s_data, s_data + torch.tensor([1.0, -2.0, 0.5]))
    torch.testing.assert_close(
        model.predict_sampled(s, a), s + torch.tensor([1.0, -2.0, 0.5]), atol=1e-5, rtol=0
    )


def test_per_row_member_sampling_is_uniform_and_consistent():
    model = make_model()
    rows = 40_000
    idx = model.sample_member_index((rows,), generator=torch.Generator().manual_seed(0))
    freq = torch.bincount(idx, minlength=N).float() / rows
    # binomial std of a frequency is sqrt(p(1-p)/rows) ~ 0.0022: 0.01 is ~4.6 std
    assert (freq - 1 / N).abs().max() < 0.01
    s, a = torch.randn(64, OBS), torch.rand(64, ACT)
    index = model.sample_member_index((64,), generator=torch.Generator().manual_seed(1))
    sampled = model.predict_sampled(s, a, member_index=index)
    all_preds = model.predict_all(s, a)
    torch.testing.assert_close(sampled, all_preds[index, torch.arange(64)])
    # without an index, every row is one of the members' predictions
    out = model(TensorDict({"observation": s, "action": a}, [64]))["next", "observation"]
    match = (all_preds - out).abs().amax(-1) < 1e-6  # (N, 64)
    assert match.any(0).all()


def test_disagreement_forms_on_hand_built_predictions():
    # N = 3 members, one row, D = 2, both dims [0, 0, 3]: mean 1, deviations (-1, -1, 2)
    p = torch.tensor([[[0.0, 0.0]], [[0.0, 0.0]], [[3.0, 3.0]]])
    paper = DynamicsEnsemble.disagreement_from_predictions(p, "paper")
    code = DynamicsEnsemble.disagreement_from_predictions(p, "code")
    torch.testing.assert_close(paper, torch.tensor([4.0]))  # (1/3) * (2 + 2 + 8)
    torch.testing.assert_close(code, torch.tensor([3.0]))  # var_unbiased = 6/2, mean over D
    one = DynamicsEnsemble.disagreement_from_predictions(p[:1], "code")
    torch.testing.assert_close(one, torch.tensor([0.0]))


def test_disagreement_zero_for_identical_members_and_normalized_scale():
    model = make_model()
    with torch.no_grad():
        for layer in model.net.layers:
            layer.weight.copy_(layer.weight[:1].expand_as(layer.weight))
            layer.bias.copy_(layer.bias[:1].expand_as(layer.bias))
    s, a = torch.randn(5, OBS), torch.rand(5, ACT)
    torch.testing.assert_close(model.disagreement(s, a), torch.zeros(5))
    model2 = make_model()
    raw = model2.disagreement(s, a, normalized=False)
    # residual scale kept at 1: the observation scale 2 only changes the inputs and the
    # units in which the disagreement is measured (s' / 2)
    model2.set_normalization(0.0, 2.0, residual_loc=0.0, residual_scale=1.0)
    preds = model2.predict_all(s, a)
    norm = DynamicsEnsemble.disagreement_from_predictions(preds / 2.0)
    torch.testing.assert_close(model2.disagreement(s, a), norm)
    assert raw.shape == (5,)


def test_trajectory_uncertainty_max_mean_and_mask(monkeypatch):
    model = make_model()
    per_step = torch.tensor([[0.1, 0.5, 0.2], [0.3, 0.3, 0.9]])
    monkeypatch.setattr(model, "disagreement", lambda o, a, f, normalized: per_step)
    obs, act = torch.zeros(2, 3, OBS), torch.zeros(2, 3, ACT)
    torch.testing.assert_close(model.trajectory_uncertainty(obs, act), torch.tensor([0.5, 0.9]))
    torch.testing.assert_close(
        model.trajectory_uncertainty(obs, act, reduction="mean"), per_step.mean(-1)
    )
    mask = torch.tensor([[True, True, True], [True, True, False]])
    torch.testing.assert_close(
        model.trajectory_uncertainty(obs, act, mask=mask), torch.tensor([0.5, 0.3])
    )


def test_trajectory_uncertainty_equals_max_of_step_disagreement():
    model = make_model()
    s, a = torch.randn(2, 6, OBS), torch.rand(2, 6, ACT)
    steps = torch.stack([model.disagreement(s[:, t], a[:, t], "code") for t in range(6)], -1)
    torch.testing.assert_close(model.trajectory_uncertainty(s, a, "code"), steps.amax(-1))


# ---------------------------------------------------------------------------- loss
def test_member_loss_touches_only_its_member():
    loss = DynamicsEnsembleLoss(make_model())
    td = make_batch()
    errors = loss.member_errors(td)
    assert errors.shape == (N,)
    errors[2].backward()
    for grad in layer_grads(loss.dynamics_network):
        assert grad[2].abs().sum() > 0
        assert torch.cat([grad[:2], grad[3:]]).abs().sum() == 0
    out = loss(td)
    torch.testing.assert_close(out["loss_dynamics"], loss.member_errors(td).sum())


def test_same_batch_vs_bootstrap(device, on_device, tol):
    model = make_model()
    with torch.no_grad():
        for layer in model.net.layers:
            layer.weight.copy_(layer.weight[:1].expand_as(layer.weight))
            layer.bias.copy_(layer.bias[:1].expand_as(layer.bias))
    model.to(device)
    td = make_batch(64).to(device)
    same = DynamicsEnsembleLoss(model).member_errors(td).detach()
    torch.testing.assert_close(same, same[:1].expand(N), **tol)  # identical members, same batch
    boot = DynamicsEnsembleLoss(  # a CPU generator for the bootstrap indices, on any device
        model, bootstrap=True, generator=torch.Generator().manual_seed(0)
    ).member_errors(td)
    on_device(same, boot)
    assert boot.detach().unique().numel() == N  # each member sees its own resample


def test_residual_target_mse_matches_manual():
    model = make_model()
    td = make_batch()
    out = DynamicsEnsembleLoss(model)(td)
    with torch.no_grad():
        pred = model.predict_all(td["observation"], td["action"])
    manual = (pred - td["next", "observation"]).pow(2).mean((1, 2))  # unit scales: raw units
    torch.testing.assert_close(out["mse_per_member"], manual)


def test_keys_configurable_unknown_raise_and_input_unchanged():
    loss = DynamicsEnsembleLoss(make_model())
    td = make_batch().rename_key_("action", "u")
    with pytest.raises(KeyError):
        loss(td)
    loss.set_keys(action="u")
    before = td.clone()
    out = loss(td)
    assert torch.isfinite(out["loss_dynamics"])
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    assert (td == before).all()
    assert "u" in loss.in_keys
    with pytest.raises(ValueError):
        loss.set_keys(reward="r")


def test_state_dict_round_trip():
    model = make_model(seed=0)
    model.fit_normalization(torch.randn(50, OBS) * 3 + 1)
    loss = DynamicsEnsembleLoss(model)
    other = DynamicsEnsembleLoss(make_model(seed=1))
    other.load_state_dict(loss.state_dict())
    td = make_batch()
    torch.testing.assert_close(other(td)["loss_dynamics"], loss(td)["loss_dynamics"])
    s, a = td["observation"], td["action"]
    torch.testing.assert_close(other.dynamics_network.predict_all(s, a), model.predict_all(s, a))


@pytest.fixture
def single_thread():
    # tiny matmuls: threads only add contention on a shared machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_training_on_linear_system_reduces_error(single_thread):
    torch.manual_seed(0)
    mat_a = 0.1 * torch.randn(OBS, OBS)
    mat_b = 0.5 * torch.randn(ACT, OBS)

    def batch(n: int) -> TensorDict:
        s = torch.randn(n, OBS)
        a = torch.rand(n, ACT) * 2 - 1
        return TensorDict(
            {"observation": s, "action": a, "next": {"observation": s + s @ mat_a + a @ mat_b}},
            [n],
        )

    model = DynamicsEnsemble(OBS, ACT, num_members=3, num_cells=(32, 32))
    data = batch(2048)
    model.fit_normalization(data["observation"], data["next", "observation"])
    loss = DynamicsEnsembleLoss(model)
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    test = batch(512)
    with torch.no_grad():
        initial = loss(test)["mse"]
    for _ in range(300):
        out = loss(batch(128))
        opt.zero_grad()
        out["loss_dynamics"].backward()
        opt.step()
    with torch.no_grad():
        final = loss(test)["mse"]
        pred = model.predict_mean(test["observation"], test["action"])
    assert final < 0.02 * initial
    raw_error = (pred - test["next", "observation"]).pow(2).mean()
    assert raw_error < 1e-2


@pytest.mark.parametrize("rows", [10, 12])
def test_grouped_prediction_one_balanced_member_per_row(rows, device, on_device):
    torch.manual_seed(0)
    model = DynamicsEnsemble(3, 2, num_members=4, num_cells=(16,)).to(device)
    s, a = torch.randn(rows, 3).to(device), torch.rand(rows, 2).to(device)
    all_preds = model.predict_all(s, a)  # (4, rows, 3)
    used = torch.zeros(4, rows, device=device)
    for seed in range(40):
        out = model.predict_grouped(s, a, generator=torch.Generator().manual_seed(seed))
        on_device(out)
        match = (all_preds - out).abs().amax(-1) < 1e-5  # (4, rows)
        assert bool((match.sum(0) == 1).all())  # every row is one member's prediction
        counts = match.sum(1)
        assert int(counts.max() - counts.min()) <= 1  # balanced groups (padding: +-1)
        used += match
    assert bool((used > 0).all())  # over draws every member serves every row
    # batch dims, the TensorDict mode and the planner's direct path agree in shape
    wide = model.predict_grouped(torch.randn(2, 5, 3).to(device), torch.rand(2, 5, 2).to(device))
    assert wide.shape == (2, 5, 3)
    model.mode = "grouped"
    td = model(TensorDict({"observation": s, "action": a}, [rows]))
    assert td["next", "observation"].shape == (rows, 3)
    on_device(wide, td["next", "observation"])
