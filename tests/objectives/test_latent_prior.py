import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.objectives.latent_prior import LatentPriorLoss

OBS, ACT, T, L, K = 3, 2, 9, 3, 8


def tiny_prior(state_dim: int = OBS, **kwargs) -> LatentPrior:
    cfg = dict(max_codes=T // L, embed_dim=16, num_layers=2, num_heads=2, dropout=0.0)
    cfg.update(kwargs)
    return LatentPrior(state_dim, K, **cfg)


def tiny_vqvae(obs: int = OBS) -> TrajectoryVQVAE:
    return TrajectoryVQVAE(
        obs,
        ACT,
        horizon=T,
        latent_step=L,
        num_codes=K,
        code_dim=4,
        embed_dim=16,
        num_layers=1,
        num_heads=2,
        dropout=0.1,
    )


def batch(b: int = 4) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "observation": torch.randn(b, T, OBS, generator=g),
            "action": torch.randn(b, T, ACT, generator=g),
            "return_to_go": torch.randn(b, T, 1, generator=g),
            ("next", "reward"): torch.randn(b, T, 1, generator=g),
            "desired_goal": torch.randn(b, T, 2, generator=g),
        },
        batch_size=[b, T],
    )


def test_prior_shapes_and_empty_prefix():
    prior = tiny_prior().eval()
    s = torch.randn(5, OBS)
    assert prior(torch.zeros(5, 0, dtype=torch.long), s).shape == (5, 1, K)
    lp = prior.next_log_prob(torch.zeros(5, 0, dtype=torch.long), s)
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(5))
    with pytest.raises(ValueError):
        prior(torch.zeros(5, T // L, dtype=torch.long), s)


def test_prior_is_causal():
    prior = tiny_prior().eval()
    s = torch.randn(6, OBS)
    codes = torch.randint(0, K, (6, 2))
    other = codes.clone()
    other[:, 1] = (other[:, 1] + 3) % K
    a, b = prior(codes, s), prior(other, s)
    # logits of z_1 and z_2 do not depend on z_2
    torch.testing.assert_close(a[:, :2], b[:, :2])
    assert not torch.allclose(a[:, 2], b[:, 2])
    # and they depend on the state
    assert not torch.allclose(prior(codes, s + 1.0)[:, 0], a[:, 0])


def test_log_prob_is_sum_of_conditionals():
    prior = tiny_prior().eval()
    s = torch.randn(4, OBS)
    codes = torch.randint(0, K, (4, 3))
    expected = sum(
        prior.next_log_prob(codes[:, :t], s).gather(-1, codes[:, t : t + 1])[:, 0] for t in range(3)
    )
    torch.testing.assert_close(prior.log_prob(codes, s), expected)


def test_prior_loss_is_cross_entropy_on_vqvae_codes():
    vqvae, prior = tiny_vqvae(), tiny_prior()
    loss = LatentPriorLoss(prior, vqvae)
    td = batch()
    out = loss(td)
    tokens = vqvae.make_tokens(
        td["observation"], td["action"], td["next", "reward"], td["return_to_go"]
    )
    codes = vqvae.encode_indices(tokens)
    expected = -prior.log_prob(codes, td["observation"][:, 0]).mean() / codes.shape[1]
    torch.testing.assert_close(out["loss_prior"], expected)
    assert 0 <= out["prior_accuracy"] <= 1
    assert not out["prior_perplexity"].requires_grad


def test_gradients_reach_only_the_prior_and_codebook_frozen(device, on_device):
    vqvae, prior = tiny_vqvae(), tiny_prior()
    loss = LatentPriorLoss(prior, vqvae).to(device)
    loss.train()
    assert prior.training and not vqvae.training
    codebook = vqvae.quantizer.codebook.clone()
    loss(batch().to(device))["loss_prior"].backward()
    assert all(p.grad is None for p in vqvae.parameters())
    assert all(p.grad is not None for p in prior.parameters())
    on_device(codebook, *(p.grad for p in prior.parameters()))
    torch.testing.assert_close(vqvae.quantizer.codebook, codebook)


def test_prior_loss_keys_input_unchanged_state_dict():
    vqvae, prior = tiny_vqvae(), tiny_prior()
    loss = LatentPriorLoss(prior, vqvae)
    td = batch()
    td.rename_key_("observation", "obs")
    loss.set_keys(observation="obs")
    with pytest.raises(ValueError):
        loss.set_keys(foo="bar")
    before = td.clone()
    out = loss(td)
    assert (td == before).all()
    other = LatentPriorLoss(tiny_prior(), tiny_vqvae())
    other.load_state_dict(loss.state_dict())
    other.set_keys(observation="obs")
    loss.eval(), other.eval()
    torch.testing.assert_close(other(td)["loss_prior"], loss(td)["loss_prior"])
    assert torch.isfinite(out["loss_prior"])


def test_prior_loss_goal_conditioned_and_k_mismatch():
    vqvae, prior = tiny_vqvae(OBS + 2), tiny_prior(OBS + 2)
    loss = LatentPriorLoss(prior, vqvae, goal_conditioned=True)
    assert torch.isfinite(loss(batch())["loss_prior"])
    with pytest.raises(ValueError, match="codes"):
        LatentPriorLoss(
            LatentPrior(OBS, K + 1, max_codes=3, embed_dim=8, num_layers=1, num_heads=2),
            tiny_vqvae(),
        )


def test_prior_learns_a_state_dependent_code():
    torch.manual_seed(0)
    prior = tiny_prior(num_layers=1)
    opt = torch.optim.Adam(prior.parameters(), lr=1e-2)
    s = torch.randn(64, OBS)
    codes = torch.stack([(s[:, 0] > 0).long() * 5, torch.full((64,), 2)], dim=1)
    for _ in range(30):
        opt.zero_grad()
        loss = -prior.log_prob(codes, s).mean()
        loss.backward()
        opt.step()
    prior.eval()
    with torch.no_grad():
        pred = prior(codes[:, :1], s).argmax(-1)
    assert (pred == codes).float().mean() > 0.95
