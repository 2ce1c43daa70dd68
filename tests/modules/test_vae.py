"""VAE latent-distance baseline of MBOLD: VAEs, VAELoss and the VAELatentDistance cost."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_goalplan.modules.vae import ConvVAE, StateVAE, VAELatentDistance
from torchrl_goalplan.objectives.vae import VAELoss
from torchrl_goalplan.planners import GoalConditionedCEMPlanner


def test_conv_vae_shapes_range_and_errors():
    torch.manual_seed(0)
    vae = ConvVAE(6, image_size=16, filters=(4, 8))
    frames = torch.randint(0, 256, (2, 3, 16, 16, 3), dtype=torch.uint8)
    recon, mu, logvar = vae(frames)
    assert recon.shape == frames.shape and mu.shape == logvar.shape == (2, 3, 6)
    assert recon.min() >= 0 and recon.max() <= 255
    torch.testing.assert_close(vae(frames, sample=False)[0], vae.decode(mu))
    with pytest.raises(ValueError, match="frames must be"):
        vae.encode(frames.permute(0, 1, 4, 2, 3))
    with pytest.raises(ValueError, match="divisible"):
        ConvVAE(6, image_size=18, filters=(4, 8))


def test_loss_terms_gradients_keys_and_input_unchanged(device, on_device):
    torch.manual_seed(0)
    vae = ConvVAE(4, image_size=16, filters=(4, 8)).to(device)
    loss = VAELoss(vae, beta=0.5, scale=255.0).to(device)
    loss.set_keys(observation="pixels")
    td = TensorDict(pixels=torch.randint(0, 256, (4, 16, 16, 3), dtype=torch.uint8), batch_size=[4])
    td = td.to(device)
    before = td.clone()
    out = loss(td)
    on_device(out)
    torch.testing.assert_close(out["loss_kl"], 0.5 * out["kl"])
    (out["loss_reconstruction"] + out["loss_kl"]).backward()
    grads = [p.grad for p in loss.vae_network_params.values(True, True)]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    on_device(*grads)
    assert (td == before).all()
    with pytest.raises(KeyError, match="pixels"):
        loss(TensorDict(observation=td["pixels"], batch_size=[4]))
    with pytest.raises(ValueError):
        loss.set_keys(bogus="x")
    with pytest.raises(ValueError, match="beta"):
        VAELoss(vae, beta=-1.0)


def test_state_vae_learns_a_latent_that_orders_distances():
    # states on a 1-d line embedded in 4-d: after training, the latent distance to a goal grows
    # with the distance along the line; CEM with the latent cost then steps towards the goal.
    torch.manual_seed(0)
    direction = torch.tensor([1.0, -0.5, 0.25, 2.0])
    u = torch.rand(512, 1) * 4 - 2
    data = u * direction
    vae = StateVAE(4, 1, num_cells=(32,))
    vae.fit_normalization(data)
    loss = VAELoss(vae, beta=1e-3)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for _ in range(300):
        idx = torch.randint(0, 512, (64,))
        out = loss(TensorDict(observation=data[idx], batch_size=[64]))
        opt.zero_grad()
        (out["loss_reconstruction"] + out["loss_kl"]).backward()
        opt.step()
    cost = VAELatentDistance(vae)
    goal = torch.zeros(1, 4)
    steps = torch.tensor([0.0, 0.5, 1.0, 1.5])[:, None] * direction  # (4, 4)
    with torch.no_grad():
        d = cost(steps[:, None], goal.expand(4, 4))
    assert (d[1:] > d[:-1]).all()

    def model(obs, actions):  # move along the line
        return obs.unsqueeze(1) + actions.cumsum(1) * direction

    planner = GoalConditionedCEMPlanner(
        model,
        cost,
        Bounded(-0.2, 0.2, shape=(1,)),
        init_std=0.2,
        horizon=4,
        replan_every=1,
        num_candidates=64,
    )
    with torch.no_grad():
        res = planner.plan(1.5 * direction[None], goal)
    assert float(res.actions.sum()) < -0.4  # moves towards u = 0
