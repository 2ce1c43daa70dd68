"""BC / GCSL / WGCSL loss (objectives/gcsl.py) and the small goal-conditioned actor."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_goalplan.modules.gc_actor import GCActor
from torchrl_goalplan.modules.goal_value import GoalValue
from torchrl_goalplan.objectives.gcsl import GCSLLoss, WGCSLLoss

OBS, GOAL, ACT, B = 4, 2, 3, 16


def make_batch(b: int = B, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, OBS, generator=g),
            "desired_goal": torch.randn(b, GOAL, generator=g),
            "action": torch.rand(b, ACT, generator=g) * 2 - 1,
            "goal_info": {"offset": torch.randint(-1, 10, (b,), generator=g)},
            "next": {
                "observation": torch.randn(b, OBS, generator=g),
                "reward": (torch.rand(b, 1, generator=g) > 0.5).float(),
            },
        },
        [b],
    )


def make_actor(seed: int = 0, goal_dim: int = GOAL) -> GCActor:
    torch.manual_seed(seed)
    return GCActor(OBS, goal_dim, ACT, num_cells=(16,))


def grads(params) -> dict:
    return {
        k: p.grad
        for k, p in params.items(True, True)
        if isinstance(p, torch.nn.Parameter) and p.requires_grad
    }


def test_gcsl_is_plain_mse_regression():
    actor = make_actor()
    loss = GCSLLoss(actor)
    td = make_batch()
    out = loss(td)
    expected = (actor(td.clone())["action"] - td["action"]).pow(2).sum(-1).mean()
    torch.testing.assert_close(out["loss_actor"], expected)
    assert float(out["weight"]) == 1.0
    assert set(loss.in_keys) == {"observation", "desired_goal", "action"}


def test_bc_reads_no_goal_and_refuses_weights():
    loss = GCSLLoss(make_actor(goal_dim=0), goal_key=None)
    td = make_batch().exclude("desired_goal", "goal_info", "next")
    assert "desired_goal" not in loss.in_keys
    loss(td)["loss_actor"].backward()
    with pytest.raises(ValueError, match="plain BC"):
        GCSLLoss(make_actor(goal_dim=0), goal_key=None, discount_weighting=True)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="likelihood"):
        GCSLLoss(make_actor(), likelihood="l3")
    with pytest.raises(TypeError, match="get_dist"):
        GCSLLoss(make_actor(), likelihood="log_prob")
    with pytest.raises(ValueError, match="max_weight"):
        GCSLLoss(make_actor(), max_weight=0.0)
    loss = GCSLLoss(make_actor())
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")
    with pytest.raises(KeyError, match="actor's in_keys"):
        loss(make_batch().exclude("desired_goal"))
    # advantage weights without a value network or a precomputed advantage
    with pytest.raises(KeyError, match="advantage"):
        GCSLLoss(make_actor(), advantage_weighting=True)(make_batch())
    with pytest.raises(KeyError, match="offset"):
        GCSLLoss(make_actor(), discount_weighting=True)(make_batch().exclude("goal_info"))


def test_discount_weight_is_gamma_power_offset():
    actor = make_actor()
    loss = GCSLLoss(actor, discount_weighting=True, gamma=0.9, likelihood="mse")
    td = make_batch()
    per_sample = (actor(td.clone())["action"] - td["action"]).pow(2).sum(-1)
    w = 0.9 ** td["goal_info", "offset"].clamp_min(0).float()  # other-episode goals: 1
    torch.testing.assert_close(loss(td)["loss_actor"], (w * per_sample).mean())


def test_advantage_weight_and_clip_from_precomputed_advantage():
    actor = make_actor()
    loss = GCSLLoss(actor, advantage_weighting=True, beta=2.0, max_weight=3.0)
    td = make_batch()
    adv = torch.linspace(-2, 2, B)
    td["advantage"] = adv[:, None]
    per_sample = (actor(td.clone())["action"] - td["action"]).pow(2).sum(-1)
    w = torch.exp(2.0 * adv).clamp(max=3.0)
    out = loss(td)
    torch.testing.assert_close(out["loss_actor"], (w * per_sample).mean())
    torch.testing.assert_close(out["advantage"], adv.mean())


def test_best_advantage_filter_schedule_and_threshold(device, on_device, tol):
    actor = make_actor().to(device)
    loss = GCSLLoss(
        actor,
        best_advantage_filter=True,
        filter_percentile_delta=25.0,
        filter_percentile_max=50.0,
        filter_min_weight=0.1,
        filter_queue_size=B,
    ).to(device)  # the queue and the schedule are buffers: they move with the loss
    on_device(loss.advantage_queue, loss.filter_percentile, loss.queue_cursor)
    td = make_batch().to(device)
    adv = torch.arange(B, dtype=torch.float32, device=device)
    td["advantage"] = adv[:, None]
    per_sample = (actor(td.clone())["action"] - td["action"]).pow(2).sum(-1).detach()
    percentiles, thresholds, losses = [], [], []
    for _ in range(3):
        out = loss(td)
        on_device(out)
        percentiles.append(float(out["filter_percentile"]))
        thresholds.append(float(out["filter_threshold"]))
        losses.append(out["loss_actor"].detach())
    assert percentiles == [25.0, 50.0, 50.0]  # rises by delta per call, capped
    # thresholds use the percentile before the call: 0, 25, 50 % of 0..15
    torch.testing.assert_close(
        torch.tensor(thresholds), torch.quantile(adv.cpu(), torch.tensor([0, 0.25, 0.5]))
    )
    keep = adv >= torch.quantile(adv, 0.5)
    expected = (torch.where(keep, 1.0, 0.1) * per_sample).mean()
    torch.testing.assert_close(losses[2], expected, **tol)
    # evaluation mode: the schedule and the queue stay put
    state = {k: v.clone() for k, v in loss.state_dict().items() if "queue" in k or "percent" in k}
    loss.eval()
    loss(td)
    for k, v in state.items():
        torch.testing.assert_close(loss.state_dict()[k], v)


def test_wgcsl_gradients_reach_the_actor_only_and_input_unchanged(device, on_device, tol):
    value = GoalValue(OBS, GOAL, num_cells=(16,)).to(device)
    loss = WGCSLLoss(make_actor().to(device), value).to(device)
    td = make_batch().to(device)
    before = td.clone()
    out = loss(td)
    on_device(out)
    assert (td == before).all()
    out["loss_actor"].backward()
    assert all(
        g is not None and g.abs().sum() > 0 for g in grads(loss.actor_network_params).values()
    )
    on_device(*grads(loss.actor_network_params).values())
    assert all(g is None for g in grads(loss.value_network_params).values())
    # the advantage comes from V: A = r + (1 - r) gamma V(s', g) - V(s, g)
    with torch.no_grad():
        v = value(td.clone())["state_value"]
        nxt = td["next"].clone()
        nxt["desired_goal"] = td["desired_goal"]
        v_next = value(nxt)["state_value"]
        r = td["next", "reward"]
        expected = r + (1 - r) * 0.98 * v_next - v
    torch.testing.assert_close(loss.advantage(td), expected, **tol)
    for key in ("observation", "desired_goal", ("next", "observation"), ("next", "reward")):
        assert key in loss.in_keys


def test_state_dict_round_trip_keeps_the_filter_schedule():
    value = GoalValue(OBS, GOAL, num_cells=(16,))
    loss = WGCSLLoss(make_actor(), value, filter_percentile_delta=5.0)
    for _ in range(3):
        loss(make_batch())
    loss2 = WGCSLLoss(make_actor(seed=1), GoalValue(OBS, GOAL, num_cells=(16,)))
    loss2.load_state_dict(loss.state_dict())
    assert float(loss2.filter_percentile) == 15.0
    loss.eval()
    loss2.eval()
    td = make_batch(seed=3)
    torch.testing.assert_close(loss2(td)["loss_actor"], loss(td)["loss_actor"])


def test_log_prob_likelihood_with_a_probabilistic_actor():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(OBS + GOAL, 2 * ACT), NormalParamExtractor())

    class Cat(nn.Module):
        def forward(self, s, g):
            return net(torch.cat([s, g], -1))

    module = TensorDictModule(Cat(), ["observation", "desired_goal"], ["loc", "scale"])
    actor = ProbabilisticActor(
        module, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=False
    )
    loss = GCSLLoss(actor, likelihood="log_prob")
    td = make_batch()
    td["action"] = td["action"].clamp(-0.99, 0.99)
    out = loss(td)
    expected = -actor.get_dist(td.clone()).log_prob(td["action"]).mean()
    torch.testing.assert_close(out["loss_actor"], expected)
    out["loss_actor"].backward()
    assert net[0].weight.grad is not None


def test_wgcsl_prefers_the_high_advantage_action():
    """Same (s, g), two dataset actions: GCSL learns their mean, WGCSL the high-advantage one."""
    n = 256
    td = make_batch(n)
    td["observation"] = torch.zeros(n, OBS)
    td["desired_goal"] = torch.zeros(n, GOAL)
    good = torch.arange(n) % 2 == 0
    td["action"] = torch.where(good[:, None], 0.5, -0.5).expand(n, ACT).clone()
    td["advantage"] = torch.where(good, 0.5, -0.5)[:, None]
    results = {}
    for name, cls in (("gcsl", GCSLLoss), ("wgcsl", WGCSLLoss)):
        actor = make_actor()
        loss = cls(actor, filter_percentile_delta=1.0)
        opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-2)
        for _ in range(150):
            opt.zero_grad()
            loss(td)["loss_actor"].backward()
            opt.step()
        results[name] = actor(td[:1].clone())["action"].mean().item()
    assert abs(results["gcsl"]) < 0.1
    assert results["wgcsl"] > 0.4


def test_gaussian_actor_log_prob_loss_and_deterministic_mode():
    from torchrl_goalplan.modules.gc_actor import GCGaussianActor

    torch.manual_seed(0)
    actor = GCGaussianActor(OBS, GOAL, ACT, num_cells=(16,))
    td = make_batch()
    loss = GCSLLoss(actor, likelihood="log_prob")
    out = loss(td)
    expected = -actor.get_dist(td).log_prob(td["action"]).mean()
    torch.testing.assert_close(out["loss_actor"], expected)
    out["loss_actor"].backward()
    assert all(p.grad is not None for p in actor.parameters() if p.requires_grad)
    sample = actor(td.clone())["action"]
    assert sample.abs().max() <= 1
    actor.deterministic = True
    mean = actor(td.clone())["action"]
    torch.testing.assert_close(mean, actor.get_dist(td).mean)
    assert not torch.equal(sample, mean)


def test_cvae_actor_elbo_loss_matches_the_formula_and_trains_both_halves():
    from torchrl_goalplan.modules.gc_actor import GCCVAEActor

    torch.manual_seed(0)
    actor = GCCVAEActor(OBS, GOAL, ACT, num_cells=(16,), kl_weight=0.5)
    td = make_batch()
    before = td.clone()
    loss = GCSLLoss(actor, likelihood="elbo")
    torch.manual_seed(1)
    out = loss(td)
    # the same reparametrised sample, by hand
    net = actor.module
    context = torch.cat(
        [net.observation_norm(td["observation"]), net.goal_norm(td["desired_goal"])], -1
    )
    mu, log_std = net.encoder(torch.cat([context, td["action"]], -1)).chunk(2, -1)
    torch.manual_seed(1)
    z = mu + log_std.exp() * torch.randn_like(mu)
    recon = (torch.tanh(net.decoder(torch.cat([context, z], -1))) - td["action"]).pow(2).sum(-1)
    kl = 0.5 * (mu.pow(2) + log_std.exp().pow(2) - 1 - 2 * log_std).sum(-1)
    torch.testing.assert_close(out["loss_actor"], (recon + 0.5 * kl).mean())
    out["loss_actor"].backward()
    assert net.encoder[0].weight.grad.abs().sum() > 0
    assert net.decoder[0].weight.grad.abs().sum() > 0
    assert (td == before).all()  # the input is not modified


def test_cvae_actor_acting_modes_and_errors():
    from torchrl_goalplan.modules.gc_actor import GCCVAEActor

    torch.manual_seed(0)
    actor = GCCVAEActor(OBS, GOAL, ACT, num_cells=(16,), latent_clip=0.5)
    td = make_batch()
    a1, a2 = actor(td.clone())["action"], actor(td.clone())["action"]
    assert a1.shape == (B, ACT) and a1.abs().max() <= 1
    assert not torch.equal(a1, a2)  # z is sampled
    actor.deterministic = True
    z0 = actor.module.decode(
        torch.cat([actor.module.observation_norm(td["observation"]),
                   actor.module.goal_norm(td["desired_goal"])], -1),
        torch.zeros(B, 2 * ACT),
    )  # fmt: skip
    torch.testing.assert_close(actor(td.clone())["action"], z0)
    actor.deterministic = False
    assert actor.sample(td["observation"], td["desired_goal"], 5).shape == (B, 5, ACT)
    with pytest.raises(TypeError, match="negative_elbo"):
        GCSLLoss(make_actor(), likelihood="elbo")
    with pytest.raises(ValueError, match="latent_dim"):
        GCCVAEActor(OBS, GOAL, ACT, latent_dim=0)
    with pytest.raises(ValueError, match="pass a goal"):
        actor.module(td["observation"])


def test_cvae_keeps_two_action_modes_where_a_gaussian_averages_them():
    """GOPlan's figure 2: a CVAE samples both modes of a bimodal dataset, the Gaussian's mean
    falls between them; the advantage weights select the better mode."""
    from torchrl_goalplan.modules.gc_actor import GCCVAEActor, GCGaussianActor

    n = 64
    td = make_batch(n)
    td["observation"] = torch.zeros(n, OBS)
    td["desired_goal"] = torch.zeros(n, GOAL)
    good = torch.arange(n) % 2 == 0
    td["action"] = torch.where(good[:, None], 0.7, -0.7).expand(n, ACT).clone()
    td["advantage"] = torch.where(good, 0.1, -0.1)[:, None]
    torch.manual_seed(0)
    results = {}
    for name, actor, kwargs in (
        ("cvae", GCCVAEActor(OBS, GOAL, ACT, num_cells=(32,), latent_clip=None), {}),
        ("wcvae", GCCVAEActor(OBS, GOAL, ACT, num_cells=(32,), latent_clip=None),
         {"advantage_weighting": True, "beta": 60.0}),
        ("gauss", GCGaussianActor(OBS, GOAL, ACT, num_cells=(32,)), {}),
    ):  # fmt: skip
        loss = GCSLLoss(actor, likelihood="log_prob" if name == "gauss" else "elbo", **kwargs)
        opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-2)
        for _ in range(200):
            opt.zero_grad()
            loss(td)["loss_actor"].backward()
            opt.step()
        with torch.no_grad():
            actor.deterministic = name == "gauss"
            results[name] = actor(td.clone())["action"][:, 0]
    cvae = results["cvae"]
    assert (cvae > 0.4).float().mean() > 0.2 and (cvae < -0.4).float().mean() > 0.2
    assert results["gauss"].abs().max() < 0.2  # the Gaussian's mean is between the modes
    assert (results["wcvae"] > 0.4).float().mean() > 0.8  # weights pick the good mode


def test_eval_reaches_the_functional_actor():
    # the actor runs under loss.actor_network_params (convert_to_functional keeps it outside
    # _modules): loss.eval() must set its mode, here the unsquashed actor's eval-mode clamp
    torch.manual_seed(0)
    actor = GCActor(OBS, GOAL, ACT, num_cells=(16,), squash=False)
    loss = GCSLLoss(actor)
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.mul_(20.0)  # raw means far outside [-1, 1]
    data = make_batch()

    def act():
        with loss.actor_network_params.to_module(loss.actor_network):
            return loss.actor_network(data.clone())["action"]

    assert act().abs().max() > 1.0
    loss.eval()
    assert not loss.actor_network.training
    assert act().abs().max() <= 1.0
    loss.train()
    assert loss.actor_network.training and act().abs().max() > 1.0
