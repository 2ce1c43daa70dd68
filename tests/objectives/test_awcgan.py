"""GOPlan's advantage-weighted CGAN (Eqs. 5, 7, 8): networks and loss invariants."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.modules.cgan import (
    CGANDiscriminator,
    CGANDiscriminatorNet,
    CGANGenerator,
    CGANGeneratorNet,
)
from torchrl_goalplan.modules.goal_value import GoalValue
from torchrl_goalplan.objectives.awcgan import (
    AdvantageWeightedCGANLoss,
    exponential_advantage_weight,
)

OBS, GOAL, ACT, NOISE, B = 4, 2, 3, 5, 8


def make_batch(b: int = B, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, OBS, generator=g),
            "desired_goal": torch.randn(b, GOAL, generator=g),
            "action": torch.rand(b, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(b, OBS, generator=g),
                "desired_goal": torch.randn(b, GOAL, generator=g),
                "reward": (torch.rand(b, 1, generator=g) > 0.5).float(),
            },
        },
        [b],
    )


def make_nets(seed: int = 0, action_key: str = "action"):
    torch.manual_seed(seed)
    gen = CGANGenerator(OBS, GOAL, ACT, noise_dim=NOISE, num_cells=(16, 16), action_key=action_key)
    disc = CGANDiscriminator(OBS, GOAL, ACT, num_cells=(16, 16), action_key=action_key)
    value = GoalValue(OBS, GOAL, num_cells=(16,))
    return gen, disc, value


def make_loss(seed: int = 0, device: str = "cpu", **kwargs) -> AdvantageWeightedCGANLoss:
    nets = [net.to(device) for net in make_nets(seed)]
    return AdvantageWeightedCGANLoss(*nets, **kwargs).to(device)


def grads(params) -> dict:
    return {
        k: p.grad
        for k, p in params.items(True, True)
        if isinstance(p, torch.nn.Parameter) and p.requires_grad
    }


def has_grad(params) -> bool:
    return any(g is not None and g.abs().sum() > 0 for g in grads(params).values())


# ---------------------------------------------------------------------------- networks
def test_generator_sample_matches_forward_on_repeated_inputs():
    net = CGANGeneratorNet(OBS, GOAL, ACT, noise_dim=NOISE, num_cells=(16, 16)).eval()
    s, g = torch.randn(6, OBS), torch.randn(6, GOAL)
    z = torch.randn(6, 7, NOISE)
    many = net.sample(s, g, 7, noise=z)
    assert many.shape == (6, 7, ACT)
    flat = net(s.unsqueeze(1).expand(6, 7, OBS), g.unsqueeze(1).expand(6, 7, GOAL), z)
    torch.testing.assert_close(many, flat)
    assert many.abs().max() <= 1
    # different noise, different actions (the generator is stochastic)
    assert not torch.allclose(many[:, 0], many[:, 1])


def test_generator_rng_and_deterministic_mode(device, on_device, tol):
    gen = CGANGenerator(OBS, GOAL, ACT, noise_dim=NOISE, num_cells=(16,)).eval().to(device)
    s, g = torch.randn(3, OBS).to(device), torch.randn(3, GOAL).to(device)
    # a CPU generator seeds the noise whatever the device
    a1 = gen.sample(s, g, 4, generator=torch.Generator().manual_seed(3))
    a2 = gen.sample(s, g, 4, generator=torch.Generator().manual_seed(3))
    on_device(a1, a2)
    torch.testing.assert_close(a1, a2)
    gen.deterministic = True
    td = TensorDict({"observation": s, "desired_goal": g}, [3])
    out = gen(td.clone())["action"]
    on_device(out)
    torch.testing.assert_close(out, gen.module(s, g, torch.zeros(3, NOISE, device=device)), **tol)
    torch.testing.assert_close(gen.sample(s, g, 2)[:, 0], gen.sample(s, g, 2)[:, 1])


def test_discriminator_output_clipped():
    net = CGANDiscriminatorNet(OBS, GOAL, ACT, num_cells=(8,))
    with torch.no_grad():
        net.mlp[-1].bias.fill_(100.0)
    p = net(torch.randn(5, OBS), torch.rand(5, ACT), torch.randn(5, GOAL))
    torch.testing.assert_close(p, torch.full((5, 1), 0.9999))
    with torch.no_grad():
        net.mlp[-1].bias.fill_(-100.0)
    p = net(torch.randn(5, OBS), torch.rand(5, ACT), torch.randn(5, GOAL))
    torch.testing.assert_close(p, torch.full((5, 1), 1e-4))


# ---------------------------------------------------------------------------- weights
def test_weight_formula_on_hand_set_values():
    adv = torch.tensor([-1.0, -0.01, 0.0, 0.01, 0.03, 0.5])
    expected = torch.tensor([min(math.exp(60 * a), 10.0) for a in adv.tolist()])
    torch.testing.assert_close(exponential_advantage_weight(adv), expected)
    loss = make_loss(beta=2.0, max_weight=3.0, weight_offset=0.5)
    expected = torch.tensor([min(math.exp(2 * a + 0.5), 3.0) for a in adv.tolist()])
    torch.testing.assert_close(loss.weight(adv), expected)


def test_advantage_from_value_network():
    loss = make_loss()
    td = make_batch()
    v = loss.value_network.module
    with torch.no_grad():
        v_s = v(td["observation"], td["desired_goal"])
        v_next = v(td["next", "observation"], td["desired_goal"])  # root goal
    r = td["next", "reward"]
    torch.testing.assert_close(loss.advantage(td), r + (1 - r) * 0.98 * v_next - v_s)


def test_precomputed_advantage_and_discriminator_loss_formula():
    gen, disc, _ = make_nets()
    gen.eval()
    gen.deterministic = True  # fake actions fixed: the loss is a deterministic function
    td = make_batch()
    adv = torch.linspace(-0.05, 0.05, B).unsqueeze(-1)
    td["advantage"] = adv
    w = torch.exp(60 * adv).clamp(0, 10)
    with torch.no_grad():
        fake = gen.module(td["observation"], td["desired_goal"])
        d_real = disc.module(td["observation"], td["action"], td["desired_goal"])
        d_fake = disc.module(td["observation"], fake, td["desired_goal"])
    for mode, fw in (("none", 1.0), ("mean", w.mean())):
        loss = AdvantageWeightedCGANLoss(gen, disc, None, fake_weighting=mode)
        out = loss(td)
        expected_d = -(w * d_real.log()).mean() - fw * (1 - d_fake).log().mean()
        torch.testing.assert_close(out["loss_discriminator"].detach(), expected_d)
        torch.testing.assert_close(out["loss_generator"].detach(), (1 - d_fake).log().mean())
        torch.testing.assert_close(out["weight"], w.mean())
        torch.testing.assert_close(out["d_real"], d_real.mean())
        torch.testing.assert_close(out["d_fake"], d_fake.mean())
    no_value = AdvantageWeightedCGANLoss(gen, disc, None)
    with pytest.raises(KeyError):
        no_value(make_batch())


# ---------------------------------------------------------------------------- invariants
@pytest.mark.parametrize("term", ["loss_generator", "loss_discriminator"])
def test_each_term_updates_only_its_network(term, device, on_device):
    loss = make_loss(device=device)
    out = loss(make_batch().to(device))
    on_device(out[term])
    out[term].backward()
    on_device(*(g for g in grads(loss.generator_network_params).values() if g is not None))
    gen_grad = has_grad(loss.generator_network_params)
    disc_grad = has_grad(loss.discriminator_network_params)
    assert gen_grad == (term == "loss_generator")
    assert disc_grad == (term == "loss_discriminator")
    assert all(g is None for g in grads(loss.value_network_params).values())


def test_sub_losses_public_and_return_metadata():
    loss = make_loss()
    td = make_batch()
    l_d, meta_d = loss.discriminator_loss(td)
    l_g, meta_g = loss.generator_loss(td)
    assert l_d.shape == l_g.shape == torch.Size([])
    assert {"weight", "d_real", "d_fake", "advantage", "weight_clipped_fraction"} <= set(meta_d)
    assert all(not v.requires_grad for v in (*meta_d.values(), *meta_g.values()))
    assert set(loss(td).keys()) == set(loss.out_keys)


def test_keys_configurable_and_unknown_raise():
    gen, disc, value = make_nets(action_key="expert_action")
    loss = AdvantageWeightedCGANLoss(gen, disc, value)
    td = make_batch().rename_key_("action", "expert_action")
    with pytest.raises(KeyError):  # the discriminator reads "expert_action", the loss "action"
        loss(td)
    loss.set_keys(action="expert_action")
    out = loss(td)
    assert torch.isfinite(out["loss_discriminator"])
    td["next", "r2"] = torch.ones(B, 1)
    loss.set_keys(reward=("next", "r2"))
    with torch.no_grad():
        v_s = value.module(td["observation"], td["desired_goal"])
    torch.testing.assert_close(loss.advantage(td), 1.0 - v_s)
    with pytest.raises(ValueError):
        loss.set_keys(unknown_key="x")


def test_input_tensordict_unchanged():
    loss = make_loss()
    td = make_batch()
    before = td.clone()
    loss(td)
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    assert (td == before).all()


def test_state_dict_round_trip():
    loss = make_loss(seed=0)
    other = make_loss(seed=1)
    other.load_state_dict(loss.state_dict())
    for a, b in zip(loss.state_dict().values(), other.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    loss.eval()
    other.eval()
    loss.generator_network.deterministic = True
    other.generator_network.deterministic = True
    td = make_batch()
    torch.testing.assert_close(loss(td)["loss_discriminator"], other(td)["loss_discriminator"])


# ---------------------------------------------------------------------------- behaviour
@pytest.mark.parametrize("good_sign", [1.0, -1.0])
def test_weighting_selects_the_high_advantage_mode(good_sign):
    # two action modes, +-0.7, equally frequent; only the advantage says which one is good
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        gen = CGANGenerator(1, 1, 1, noise_dim=4, num_cells=(32, 32))
        disc = CGANDiscriminator(1, 1, 1, num_cells=(32, 32))
        loss = AdvantageWeightedCGANLoss(gen, disc, None)  # advantage given in the batch
        opt_g = torch.optim.Adam(gen.parameters(), lr=1e-3)
        opt_d = torch.optim.Adam(disc.parameters(), lr=1e-3)
        for _ in range(150):
            good = torch.rand(128, 1) < 0.5
            mode = torch.where(good, good_sign, -good_sign)
            td = TensorDict(
                {
                    "observation": torch.zeros(128, 1),
                    "desired_goal": torch.zeros(128, 1),
                    "action": 0.7 * mode + 0.05 * torch.randn(128, 1),
                    "advantage": torch.where(good, 0.05, -0.05),  # w = 10 vs w = 0.05
                },
                [128],
            )
            for opt, sub_loss in ((opt_d, loss.discriminator_loss), (opt_g, loss.generator_loss)):
                value, _ = sub_loss(td)
                opt.zero_grad()
                value.backward()
                opt.step()
        gen.eval()
        actions = gen.sample(torch.zeros(1, 1), torch.zeros(1, 1), 1000)
        assert (actions * good_sign > 0).float().mean() > 0.9
    finally:
        torch.set_num_threads(n_threads)
