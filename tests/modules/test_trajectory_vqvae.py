import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE, VectorQuantizerEMA
from torchrl_goalplan.objectives.vqvae import (
    TrajectoryVQVAELoss,
    codebook_statistics,
    compute_returns_to_go,
)

OBS, ACT, T, L = 3, 2, 6, 3


def tiny_vqvae(**kwargs) -> TrajectoryVQVAE:
    cfg = dict(horizon=T, latent_step=L, num_codes=8, code_dim=4, embed_dim=16, num_layers=2)
    cfg.update(num_heads=2, dropout=0.0)
    cfg.update(kwargs)
    return TrajectoryVQVAE(OBS, ACT, **cfg)


def batch(b: int = 4, t: int = T, obs: int = OBS) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.randn(b, t, obs, generator=g),
            "action": torch.randn(b, t, ACT, generator=g),
            "return_to_go": torch.randn(b, t, 1, generator=g),
            ("next", "reward"): torch.randn(b, t, 1, generator=g),
            "desired_goal": torch.randn(b, t, 2, generator=g),
        },
        batch_size=[b, t],
    )


# --------------------------------------------------------------------------- quantiser
def set_codebook(vq: VectorQuantizerEMA, codes: torch.Tensor) -> None:
    vq.codebook.copy_(codes)
    vq.embed_sum.copy_(codes)
    vq.cluster_size.fill_(1.0)


def test_ema_update_matches_hand_computation(device, on_device, tol):
    vq = VectorQuantizerEMA(3, 2, decay=0.5, epsilon=0.0).to(device)
    set_codebook(vq, torch.tensor([[0.0, 0.0], [1.0, 1.0], [4.0, 4.0]], device=device))
    x = torch.tensor([[0.2, 0.0], [0.8, 1.2], [1.0, 0.8]], device=device)
    _, idx, quantized = vq(x)
    on_device(idx, quantized, *vq.buffers())
    # nearest codes: 0, 1, 1 (code 2 unused)
    assert idx.tolist() == [0, 1, 1]
    # N = 0.5 * 1 + 0.5 * [1, 2, 0] = [1, 1.5, 0.5]
    torch.testing.assert_close(vq.cluster_size.cpu(), torch.tensor([1.0, 1.5, 0.5]), **tol)
    # m = 0.5 * e + 0.5 * [[0.2, 0], [1.8, 2.0], [0, 0]] = [[0.1, 0], [1.4, 1.5], [2, 2]]
    embed_sum = torch.tensor([[0.1, 0.0], [1.4, 1.5], [2.0, 2.0]])
    torch.testing.assert_close(vq.embed_sum.cpu(), embed_sum, **tol)
    # e = m / N (epsilon = 0: no smoothing)
    expected = torch.tensor([[0.1, 0.0], [1.4 / 1.5, 1.0], [4.0, 4.0]])
    torch.testing.assert_close(vq.codebook.cpu(), expected, **tol)
    torch.testing.assert_close(quantized.cpu(), expected[[0, 1, 1]], **tol)
    assert vq.steps_unused.tolist() == [0, 0, 1]


def test_ema_laplace_smoothing_and_empty_code():
    eps = 0.1
    vq = VectorQuantizerEMA(3, 2, decay=0.5, epsilon=eps)
    set_codebook(vq, torch.tensor([[0.0, 0.0], [1.0, 1.0], [4.0, 4.0]]))
    # a code whose count and sum are already zero: no division by zero
    vq.cluster_size[2] = 0.0
    vq.embed_sum[2] = 0.0
    x = torch.tensor([[0.2, 0.0], [0.8, 1.2], [1.0, 0.8]])
    vq(x)
    n = torch.tensor([1.0, 1.5, 0.0])
    smoothed = (n + eps) / (n.sum() + 3 * eps) * n.sum()
    m = torch.tensor([[0.1, 0.0], [1.4, 1.5], [0.0, 0.0]])
    torch.testing.assert_close(vq.codebook, m / smoothed[:, None])
    assert torch.isfinite(vq.codebook).all()


def test_eval_mode_does_not_update():
    vq = VectorQuantizerEMA(4, 2).eval()
    before = vq.codebook.clone()
    vq(torch.randn(10, 2))
    torch.testing.assert_close(vq.codebook, before)


def test_dead_code_reinitialised_from_batch():
    vq = VectorQuantizerEMA(3, 2, decay=0.5, epsilon=1e-5, dead_code_patience=2)
    set_codebook(vq, torch.tensor([[0.0, 0.0], [1.0, 1.0], [100.0, 100.0]]))
    x = torch.tensor([[0.1, 0.0], [0.9, 1.1], [1.0, 0.9]])
    vq(x)
    assert vq.steps_unused.tolist() == [0, 0, 1]
    assert vq.codebook[2, 0] > 50  # not yet dead
    vq(x)
    # unused twice: replaced by one of the inputs, counters reset
    assert any(torch.allclose(vq.codebook[2], xi) for xi in x)
    assert vq.steps_unused[2] == 0 and vq.cluster_size[2] == 1.0


def test_straight_through_gradients_reach_encoder(device, on_device, tol):
    model = tiny_vqvae().to(device)
    td = batch().to(device)
    out = model(td["observation"], td["action"], td["next", "reward"], td["return_to_go"])
    on_device(out)
    out["action"].pow(2).sum().backward()
    for p in (model.embed.weight, model.to_code.weight, model.encoder[0].attn.qkv.weight):
        assert p.grad is not None and p.grad.abs().sum() > 0
        on_device(p.grad)
    assert not any(b.requires_grad for b in model.quantizer.buffers())
    # value of the straight-through tensor is the code
    feats = model.encode(
        model.make_tokens(td["observation"], td["action"], td["next", "reward"], td["return_to_go"])
    )
    z_st, idx, _ = model.quantizer.eval()(feats)
    on_device(z_st, idx)
    torch.testing.assert_close(z_st, model.quantizer.codebook[idx], **tol)


# --------------------------------------------------------------------------- causality
def test_encoder_is_causal():
    model = tiny_vqvae().eval()
    td = batch()
    tokens = model.make_tokens(
        td["observation"], td["action"], td["next", "reward"], td["return_to_go"]
    )
    t = 3
    changed = tokens.clone()
    changed[:, t + 1 :] += 10.0 * torch.randn_like(changed[:, t + 1 :])
    h0, h1 = model.encode_tokens(tokens), model.encode_tokens(changed)
    torch.testing.assert_close(h0[:, : t + 1], h1[:, : t + 1])
    assert not torch.allclose(h0[:, t + 1 :], h1[:, t + 1 :])
    # pooled latents: changing the second window leaves the first latent unchanged
    z0, z1 = model.encode(tokens), model.encode(changed)
    torch.testing.assert_close(z0[:, 0], z1[:, 0])


def test_decoder_is_causal_and_prefix_decoding_is_consistent():
    model = tiny_vqvae().eval()
    state = torch.randn(5, OBS)
    codes = torch.randint(0, 8, (5, 2))
    full = model.decode_indices(codes, state)
    prefix = model.decode_indices(codes[:, :1], state)
    assert full.batch_size == torch.Size([5, T]) and prefix.batch_size == torch.Size([5, L])
    torch.testing.assert_close(full[:, :L]["action"], prefix["action"])
    other = codes.clone()
    other[:, 1] = (other[:, 1] + 1) % 8
    torch.testing.assert_close(
        model.decode_indices(other, state)[:, :L]["reward"], full[:, :L]["reward"]
    )


def test_decoder_state_conditioning():
    model = tiny_vqvae().eval()
    codes = torch.randint(0, 8, (2, 2))
    a = model.decode_indices(codes, torch.zeros(2, OBS))["action"]
    b = model.decode_indices(codes, torch.ones(2, OBS))["action"]
    assert not torch.allclose(a, b)
    unconditional = tiny_vqvae(state_conditional=False).eval()
    a = unconditional.decode_indices(codes, torch.zeros(2, OBS))["action"]
    b = unconditional.decode_indices(codes, torch.ones(2, OBS))["action"]
    torch.testing.assert_close(a, b)


def test_horizon_must_be_multiple_of_latent_step():
    with pytest.raises(ValueError, match="multiple"):
        tiny_vqvae(horizon=7)


# --------------------------------------------------------------------------- loss
def test_loss_terms_and_weighted_mse_identity():
    model = tiny_vqvae()
    loss = TrajectoryVQVAELoss(model, action_weight=5.0)
    td = batch()
    torch.manual_seed(0)
    out = loss(td)
    names = [k for k in out.keys() if k.startswith("loss_")]
    assert set(names) == {
        "loss_reconstruction_observation",
        "loss_reconstruction_action",
        "loss_reconstruction_reward",
        "loss_reconstruction_return",
        "loss_commitment",
    }
    for k in names:
        assert out[k].shape == () and torch.isfinite(out[k])
    assert not out["codebook_usage"].requires_grad
    assert 0 < out["codebook_usage"] <= 1 and 1 <= out["codebook_perplexity"] <= 8
    # the sum of the reconstruction terms is the original weighted MSE over the whole token
    model.eval()
    out = loss(td)
    rec = model(td["observation"], td["action"], td["next", "reward"], td["return_to_go"])
    pred = torch.cat([rec["observation"], rec["action"], rec["reward"], rec["return_to_go"]], -1)
    target = model.make_tokens(
        td["observation"], td["action"], td["next", "reward"], td["return_to_go"]
    )
    w = torch.tensor([1.0] * OBS + [5.0] * ACT + [1.0, 1.0])
    expected = ((pred - target).pow(2) * w).mean()
    total = sum(out[k] for k in names if k.startswith("loss_reconstruction"))
    torch.testing.assert_close(total, expected)


def test_loss_set_keys_and_unknown_key():
    loss = TrajectoryVQVAELoss(tiny_vqvae())
    td = batch()
    td.rename_key_("observation", "state")
    td.rename_key_("return_to_go", "rtg")
    loss.set_keys(observation="state", return_to_go="rtg")
    assert loss.tensor_keys.observation == "state"
    assert "state" in loss.in_keys
    out = loss(td)
    assert torch.isfinite(out["loss_reconstruction_return"])
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_loss_goal_conditioned():
    model = tiny_vqvae()
    model_gc = TrajectoryVQVAE(
        OBS + 2,
        ACT,
        horizon=T,
        latent_step=L,
        num_codes=8,
        code_dim=4,
        embed_dim=16,
        num_layers=1,
        num_heads=2,
    )
    loss = TrajectoryVQVAELoss(model_gc, goal_conditioned=True)
    assert "desired_goal" in loss.in_keys
    assert torch.isfinite(loss(batch())["loss_reconstruction_observation"])
    with pytest.raises(RuntimeError):
        TrajectoryVQVAELoss(model, goal_conditioned=True)(batch())


def test_loss_does_not_modify_input_and_backward():
    loss = TrajectoryVQVAELoss(tiny_vqvae())
    td = batch()
    before = td.clone()
    out = loss(td)
    assert (td == before).all()
    assert set(td.keys(True)) == set(before.keys(True))
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert loss.vqvae.head.weight.grad is not None


def test_loss_state_dict_round_trip():
    loss = TrajectoryVQVAELoss(tiny_vqvae())
    loss(batch())  # one EMA update, so buffers differ from the init
    other = TrajectoryVQVAELoss(tiny_vqvae())
    other.load_state_dict(loss.state_dict())
    for (k, v), (k2, v2) in zip(loss.state_dict().items(), other.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)
    assert "vqvae.quantizer.codebook" in loss.state_dict()
    loss.eval(), other.eval()
    td = batch()
    torch.testing.assert_close(loss(td)["loss_commitment"], other(td)["loss_commitment"])


def test_short_training_reduces_loss():
    torch.manual_seed(0)
    model = tiny_vqvae()
    loss = TrajectoryVQVAELoss(model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    td = batch(b=8)

    def total():
        out = loss(td)
        return sum(v for k, v in out.items() if k.startswith("loss_"))

    first = total().item()
    for _ in range(15):
        opt.zero_grad()
        total().backward()
        opt.step()
    assert total().item() < 0.85 * first


def test_codebook_statistics():
    usage, ppl = codebook_statistics(torch.tensor([[0, 0], [0, 0]]), 4)
    assert usage == 0.25 and ppl == pytest.approx(1.0)
    usage, ppl = codebook_statistics(torch.arange(4), 4)
    assert usage == 1.0 and ppl == pytest.approx(4.0)


# --------------------------------------------------------------------------- returns-to-go
def test_returns_to_go_hand_examples():
    r = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    ep = torch.tensor([7, 7, 7, 3, 3, 9])
    out = compute_returns_to_go(r, ep, discount=0.5)
    expected = torch.tensor([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0, 4 + 0.5 * 5, 5.0, 6.0])
    torch.testing.assert_close(out, expected)
    # undiscounted, (N, 1) shape kept
    out = compute_returns_to_go(r[:, None], ep, discount=1.0)
    torch.testing.assert_close(out, torch.tensor([[6.0], [5.0], [3.0], [9.0], [5.0], [6.0]]))
    # discount 0: the reward itself
    torch.testing.assert_close(compute_returns_to_go(r, ep, discount=0.0), r)


def test_returns_to_go_termination_penalty_and_long_episode():
    r = torch.zeros(3)
    term = torch.tensor([False, False, True])
    out = compute_returns_to_go(r, torch.zeros(3), 0.5, terminated=term, termination_penalty=-100.0)
    torch.testing.assert_close(out, torch.tensor([-25.0, -50.0, -100.0]))
    # a long episode against a per-step loop
    g = torch.Generator().manual_seed(0)
    r = torch.rand(1000, generator=g)
    ep = torch.cat([torch.zeros(600), torch.ones(400)]).long()
    out = compute_returns_to_go(r, ep, 0.99)
    ref = torch.zeros(1000, dtype=torch.float64)
    for i in reversed(range(1000)):
        nxt = ref[i + 1] if i + 1 < 1000 and ep[i + 1] == ep[i] else 0.0
        ref[i] = r[i].double() + 0.99 * nxt
    torch.testing.assert_close(out, ref.float())
