import copy
import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded

from torchrl_goalplan.modules.latent_prior import LatentPrior
from torchrl_goalplan.modules.trajectory_vqvae import TrajectoryVQVAE
from torchrl_goalplan.planners.latent_beam import DiscountedReturnScore, LatentBeamPlanner


class ToyDecoder(nn.Module):
    """Decoder with known outputs.

    Each code covers ``latent_step`` steps; the reward of a step is ``reward[code]`` plus
    ``bonus`` when the code equals ``round(state[0])``; the return-to-go is ``value[code]``; the
    action is the code itself; the observation moves by ``move[code]`` per step in dim 0.
    """

    def __init__(self, reward, value=None, latent_step=1, bonus=0.0, move=None):
        super().__init__()
        # buffers: the toy moves with .to(device) like a real decoder
        self.register_buffer("reward", torch.as_tensor(reward, dtype=torch.float32))
        k = self.reward.shape[0]
        value = torch.zeros(k) if value is None else torch.as_tensor(value).float()
        move = torch.zeros(k) if move is None else torch.as_tensor(move).float()
        self.register_buffer("value", value)
        self.register_buffer("move", move)
        self.latent_step = latent_step
        self.num_codes = k
        self.bonus = bonus

    def decode_indices(self, indices, state):
        steps = torch.repeat_interleave(indices, self.latent_step, dim=1)  # (M, T)
        m, t = steps.shape
        r = self.reward[steps] + self.bonus * (steps == state[:, :1].round().long()).float()
        obs = state[:, None].repeat(1, t, 1)
        obs[..., 0] = obs[..., 0] + self.move[steps].cumsum(1)
        return TensorDict(
            {
                "observation": obs,
                "action": steps[..., None].float(),
                "reward": r[..., None],
                "return_to_go": self.value[steps][..., None],
            },
            batch_size=[m, t],
        )


class ToyPrior(nn.Module):
    """Markov prior: ``p(z_1) = softmax(first)``, ``p(z_t | z_{t-1}) = softmax(trans[z_{t-1}])``."""

    def __init__(self, first, trans):
        super().__init__()
        self.register_buffer("first", torch.as_tensor(first, dtype=torch.float32))
        self.register_buffer("trans", torch.as_tensor(trans, dtype=torch.float32))

    def next_log_prob(self, codes, state):
        if codes.shape[1] == 0:
            return self.first.log_softmax(-1).expand(codes.shape[0], -1)
        return self.trans[codes[:, -1]].log_softmax(-1)


def brute_force(decoder, prior, state, num_codes, discount, weight, threshold):
    """Best code sequence and objective by enumeration, for one state ``(S,)``."""
    k = decoder.num_codes
    best, best_val = None, -math.inf
    bound = num_codes * math.log(threshold)
    for seq in itertools.product(range(k), repeat=num_codes):
        codes = torch.tensor([seq])
        traj = decoder.decode_indices(codes, state[None])
        r, big_r = traj["reward"][0, :, 0], traj["return_to_go"][0, -1, 0]
        ret = sum(discount**t * r[t] for t in range(len(r) - 1)) + discount ** (len(r) - 1) * big_r
        logp = prior.next_log_prob(codes[:, :0], state[None])[0, seq[0]]
        for i in range(1, num_codes):
            logp = logp + prior.next_log_prob(codes[:, :i], state[None])[0, seq[i]]
        val = ret + weight * min(float(logp), bound) if weight else ret
        if val > best_val:
            best, best_val = list(seq), float(val)
    return best, best_val


def random_problem(k=3, seed=0, latent_step=1, bonus=0.0):
    g = torch.Generator().manual_seed(seed)
    decoder = ToyDecoder(
        torch.randn(k, generator=g),
        torch.randn(k, generator=g),
        latent_step=latent_step,
        bonus=bonus,
    )
    prior = ToyPrior(torch.randn(k, generator=g), 2.0 * torch.randn(k, k, generator=g))
    return decoder, prior


@pytest.mark.parametrize("latent_step", [1, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exhaustive_beam_matches_brute_force(seed, latent_step, device, on_device):
    k, m = 3, 3
    decoder, prior = random_problem(k, seed, latent_step)
    state = torch.zeros(1, 2)
    codes, val = brute_force(decoder, prior, state[0], m, 0.9, 2.0, 0.3)  # on the CPU
    planner = LatentBeamPlanner(
        decoder,
        prior,
        horizon=m * latent_step,
        beam_width=k ** (m - 1),
        expansion=k,
        replacement=False,
        discount=0.9,
        prob_threshold=0.3,
        prob_weight=2.0,
    ).to(device)
    out = planner.plan(state.to(device))
    on_device(out)
    assert out["codes"][0].tolist() == codes
    assert out["objective"][0].item() == pytest.approx(val, abs=1e-5)
    assert out["action"][0].item() == codes[0]
    assert out["trajectory"].batch_size == torch.Size([1, m * latent_step])


def test_batched_envs_each_get_their_own_plan():
    # the bonus makes the best code depend on the state: env i prefers code i
    k, m = 3, 2
    decoder, prior = random_problem(k, seed=3, bonus=5.0)
    planner = LatentBeamPlanner(
        decoder, prior, horizon=m, beam_width=k, expansion=k, replacement=False, prob_weight=1.0
    )
    states = torch.tensor([[0.0, 1.0], [1.0, -1.0], [2.0, 0.5]])
    out = planner.plan(states)
    for i in range(3):
        codes, val = brute_force(decoder, prior, states[i], m, 0.99, 1.0, 0.05)
        assert out["codes"][i].tolist() == codes
        assert out["objective"][i].item() == pytest.approx(val, abs=1e-5)
    assert out["codes"][:, 0].tolist() == [0, 1, 2]
    # a (2, 3)-batch of envs keeps its batch shape
    out = planner.plan(states[None].expand(2, 3, 2))
    assert out.batch_size == torch.Size([2, 3]) and out["action"].shape == (2, 3, 1)


def ood_problem():
    # code 2 has a large reward but is (almost) never seen in the data
    decoder = ToyDecoder([1.0, 0.0, 10.0], value=[1.0, 0.0, 10.0])  # R_T = r_T: a 1-step tail
    logits = torch.tensor([0.0, 0.0, -12.0])
    prior = ToyPrior(logits, logits.expand(3, 3))
    return decoder, prior


def test_ood_penalty_changes_the_choice():
    decoder, prior = ood_problem()
    kw = dict(horizon=2, beam_width=3, expansion=3, replacement=False)
    greedy = LatentBeamPlanner(decoder, prior, prob_weight=0.0, **kw).plan(torch.zeros(1, 1))
    assert greedy["codes"][0].tolist() == [2, 2]
    safe = LatentBeamPlanner(decoder, prior, **kw).plan(torch.zeros(1, 1))  # 500, 0.05
    assert safe["codes"][0].tolist() == [0, 0]
    # the paper's ablation: a tiny threshold (1e-5) makes the penalty inactive again
    loose = LatentBeamPlanner(decoder, prior, prob_threshold=1e-9, **kw).plan(torch.zeros(1, 1))
    assert loose["codes"][0].tolist() == [2, 2]
    # in-distribution plans all get the same constant bonus M * log(beta)
    expected = 1.0 + 0.99 * 1.0 + 500 * 2 * math.log(0.05)
    assert safe["objective"][0].item() == pytest.approx(expected, rel=1e-5)


def test_always_active_penalty_imitates_the_prior():
    # beta = 0.5 (the paper's "always active" ablation): the likelihood dominates the return
    decoder = ToyDecoder([0.0, 1.0, 2.0], value=[0.0, 1.0, 2.0])
    logits = torch.tensor([1.0, 0.0, -0.5])  # p = 0.63, 0.23, 0.14
    prior = ToyPrior(logits, logits.expand(3, 3))
    kw = dict(horizon=2, beam_width=3, expansion=3, replacement=False)
    bc = LatentBeamPlanner(decoder, prior, prob_threshold=0.5, **kw).plan(torch.zeros(1, 1))
    assert bc["codes"][0].tolist() == [0, 0]  # the most likely plan, the lowest return
    default = LatentBeamPlanner(decoder, prior, **kw).plan(torch.zeros(1, 1))
    assert default["codes"][0].tolist() == [2, 2]  # likely enough: the best return wins


def test_sampling_beam_search_finds_the_best_plan():
    # with replacement (TAP's sampling), B * E = 24 root samples cover the K = 3 codes
    torch.manual_seed(0)
    k = 3
    for seed in range(3):
        decoder, _ = random_problem(k, seed=seed, latent_step=3)
        prior = ToyPrior(torch.zeros(k), torch.zeros(k, k))
        planner = LatentBeamPlanner(decoder, prior, horizon=3, beam_width=4, expansion=6)
        out = planner.plan(torch.zeros(8, 1))
        codes, val = brute_force(decoder, prior, torch.zeros(1), 1, 0.99, 500.0, 0.05)
        assert (out["codes"] == torch.tensor(codes)).all()
        torch.testing.assert_close(out["objective"], torch.full((8,), val))


@pytest.mark.parametrize("mode", ["prior_shooting", "uniform"])
def test_shooting_modes(mode):
    torch.manual_seed(0)
    decoder, prior = ood_problem()
    planner = LatentBeamPlanner(
        decoder, prior if mode == "prior_shooting" else None, horizon=2, mode=mode, num_samples=64
    )
    out = planner.plan(torch.zeros(4, 1))
    if mode == "uniform":  # no likelihood term: the out-of-distribution plan wins
        assert (out["codes"] == 2).all() and (out["log_prob"] == 0).all()
    else:  # samples come from the prior, which never proposes code 2
        assert (out["codes"] == 0).all()
        assert (out["log_prob"] < 0).all()
    assert planner.num_samples == 64


def test_policy_interface_and_action_projection(device, on_device):
    decoder, prior = ood_problem()
    spec = Bounded(-0.5, 0.5, shape=(1,))  # on the CPU, whatever the planner's device
    planner = LatentBeamPlanner(
        decoder,
        prior,
        horizon=2,
        beam_width=3,
        expansion=3,
        prob_weight=0.0,
        replacement=False,
        action_spec=spec,
    ).to(device)
    assert planner.in_keys == ["observation"] and planner.out_keys == ["action"]
    td = TensorDict({"observation": torch.zeros(5, 1)}, batch_size=[5]).to(device)
    out = planner(td)
    assert out is td
    on_device(td["action"])
    assert (td["action"] == 0.5).all()  # code 2 as action, clipped to the spec
    single = planner(TensorDict({"observation": torch.zeros(1)}, batch_size=[]).to(device))
    on_device(single["action"])
    assert single["action"].shape == (1,) and spec.is_in(single["action"])


def test_goal_conditioned_planning_with_learned_distance():
    # codes move the first observation dim by -1, 0, +1 per step; score = -|x_T - g|
    decoder = ToyDecoder([0.0, 0.0, 0.0], latent_step=1, move=[-1.0, 0.0, 1.0])
    prior = ToyPrior(torch.zeros(3), torch.zeros(3, 3))

    def distance_score(traj):
        return -(traj["observation"][:, -1, 0] - traj["goal"][:, -1, 0]).abs()

    planner = LatentBeamPlanner(
        decoder,
        prior,
        horizon=2,
        beam_width=3,
        expansion=3,
        replacement=False,
        prob_weight=0.0,
        score_fn=distance_score,
        goal_key="desired_goal",
    )
    assert planner.in_keys == ["observation", "desired_goal"]
    td = TensorDict(
        {"observation": torch.zeros(3, 2), "desired_goal": torch.tensor([[2.0], [-2.0], [1.0]])},
        batch_size=[3],
    )
    out = planner.plan(td["observation"], td["desired_goal"])
    assert out["codes"][0].tolist() == [2, 2] and out["codes"][1].tolist() == [0, 0]
    assert sorted(out["codes"][2].tolist()) == [1, 2]
    assert out["trajectory"]["observation"].shape == (3, 2, 2)
    planner(td)
    assert td["action"][:2, 0].tolist() == [2.0, 0.0]


def test_invalid_arguments():
    decoder, prior = ood_problem()
    with pytest.raises(ValueError, match="mode"):
        LatentBeamPlanner(decoder, prior, horizon=2, mode="cem")
    with pytest.raises(ValueError, match="prior"):
        LatentBeamPlanner(decoder, None, horizon=2)
    with pytest.raises(ValueError, match="multiple"):
        LatentBeamPlanner(
            TrajectoryVQVAE(
                2, 1, horizon=6, num_codes=4, code_dim=2, embed_dim=8, num_layers=1, num_heads=2
            ),
            prior,
            horizon=5,
        )
    with pytest.raises(ValueError, match="exceeds"):
        LatentBeamPlanner(
            TrajectoryVQVAE(
                2, 1, horizon=6, num_codes=4, code_dim=2, embed_dim=8, num_layers=1, num_heads=2
            ),
            prior,
            horizon=9,
        )


def test_default_score():
    traj = TensorDict(
        {
            "reward": torch.tensor([[[1.0], [2.0], [3.0]]]),
            "return_to_go": torch.tensor([[[0.0], [0.0], [7.0]]]),
        },
        batch_size=[1, 3],
    )
    assert DiscountedReturnScore(0.5)(traj).item() == pytest.approx(1 + 0.5 * 2 + 0.25 * 7)


def test_rollout_with_real_models():
    from torchrl.envs import GymEnv

    torch.manual_seed(0)
    env = GymEnv("Pendulum-v1")
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    vqvae = TrajectoryVQVAE(
        obs_dim,
        act_dim,
        horizon=6,
        num_codes=8,
        code_dim=4,
        embed_dim=16,
        num_layers=1,
        num_heads=2,
    ).eval()
    with torch.no_grad():  # large random actions, so that the projection matters
        vqvae.head.weight.mul_(100.0)
    prior = LatentPrior(obs_dim, 8, max_codes=2, embed_dim=16, num_layers=1, num_heads=2).eval()
    planner = LatentBeamPlanner(
        vqvae, prior, horizon=6, beam_width=4, expansion=2, action_spec=env.action_spec
    )
    rollout = env.rollout(3, planner)
    assert rollout.batch_size == torch.Size([3])
    assert env.action_spec.is_in(rollout["action"][0])
    assert (rollout["action"].abs() <= 2.0).all()
    env.close()


# --------------------------------------------------------------------------- cached decoding
def small_real_models(k=8, latent_step=2, num_latents=3, obs_dim=3, act_dim=2, seed=0):
    torch.manual_seed(seed)
    vqvae = TrajectoryVQVAE(
        obs_dim,
        act_dim,
        horizon=latent_step * num_latents,
        latent_step=latent_step,
        num_codes=k,
        code_dim=4,
        embed_dim=16,
        num_layers=2,
        num_heads=2,
    ).eval()
    prior = LatentPrior(
        obs_dim, k, max_codes=num_latents, embed_dim=16, num_layers=2, num_heads=2
    ).eval()
    with torch.no_grad():  # spread rewards and codes so that plans differ clearly
        vqvae.head.weight.mul_(20.0)
        prior.head.weight.mul_(20.0)
    return vqvae, prior


def test_decode_step_with_groups_equals_full_decoding():
    vqvae, _ = small_real_models()
    state = torch.randn(2, 3)
    codes = torch.randint(0, 8, (2, 3))
    # beam row b continues with 3 different last codes: rows 3 b .. 3 b + 2
    last = torch.randint(0, 8, (2, 3))
    first, cache1 = vqvae.decode_step(codes[:, 0], state)
    second, kv2 = vqvae.decode_step(codes[:, 1], state, cache1)
    cache2 = torch.cat([cache1, kv2], dim=4)
    third, kv3 = vqvae.decode_step(last.reshape(-1), state.repeat_interleave(3, 0), cache2, 3)
    assert third.shape == (6, 2, 3 + 2 + 2) and kv3.shape[2:5] == (6, 2, 2)
    for g in range(3):
        seq = torch.cat([codes[:, :2], last[:, g : g + 1]], dim=1)
        full = vqvae.decode(vqvae.quantizer.lookup(seq), state)
        got = torch.cat([first, second, third.reshape(2, 3, 2, -1)[:, g]], dim=1)
        torch.testing.assert_close(got, full, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="cached rows"):
        vqvae.decode_step(last.reshape(-1), state.repeat_interleave(3, 0), cache2, 2)
    with pytest.raises(ValueError, match="horizon"):
        vqvae.decode_step(codes[:, 0], state, torch.cat([cache2, kv2], dim=4))


def test_prior_step_equals_next_log_prob():
    _, prior = small_real_models()
    state, codes = torch.randn(4, 3), torch.randint(0, 8, (4, 2))
    lp, cache = prior.next_log_prob_step(None, state)
    torch.testing.assert_close(lp, prior.next_log_prob(codes[:, :0], state))
    for t in range(2):
        lp, cache = prior.next_log_prob_step(codes[:, t], state, cache)
        torch.testing.assert_close(lp, prior.next_log_prob(codes[:, : t + 1], state))
    assert cache.shape[4] == 3
    with pytest.raises(ValueError, match="at most"):
        prior.next_log_prob_step(codes[:, 0], state, cache)
    with pytest.raises(ValueError, match="first call"):
        prior.next_log_prob_step(codes[:, 0], state)


@pytest.mark.parametrize("exhaustive", [True, False])
def test_cached_beam_search_equals_uncached(exhaustive, device, on_device):
    vqvae, prior = small_real_models(k=4 if exhaustive else 8)
    vqvae.to(device), prior.to(device)
    kw = dict(horizon=6, replacement=False, prob_weight=0.5, prob_threshold=0.3)
    if exhaustive:  # K = 4, M = 3: B = K^2 and E = K enumerate every plan
        kw.update(beam_width=16, expansion=4)
    else:  # a real (pruning) search; identical random draws from the same seed
        kw.update(beam_width=3, expansion=2)
    cached = LatentBeamPlanner(vqvae, prior, use_cache=True, **kw)
    uncached = LatentBeamPlanner(vqvae, prior, use_cache=False, **kw)
    assert cached.use_cache and not uncached.use_cache
    assert LatentBeamPlanner(vqvae, prior, **kw).use_cache  # the default with real models
    states = torch.randn(5, 3).to(device)
    torch.manual_seed(1)
    a = cached.plan(states)
    torch.manual_seed(1)
    b = uncached.plan(states)
    on_device(a, b)
    assert torch.equal(a["codes"], b["codes"])
    torch.testing.assert_close(a["objective"], b["objective"], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(a["log_prob"], b["log_prob"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a["trajectory"], b["trajectory"], rtol=1e-5, atol=1e-4)
    if exhaustive:  # and both agree with the brute-force optimum of the real models
        traj = vqvae.decode_indices(a["codes"], states)
        ret = DiscountedReturnScore(0.99)(traj)
        logp = prior.log_prob(a["codes"], states)
        expected = ret + 0.5 * logp.clamp(max=3 * math.log(0.3))
        torch.testing.assert_close(a["objective"], expected, rtol=1e-5, atol=1e-4)


@pytest.mark.filterwarnings("ignore:autocast_dtype=torch.bfloat16:RuntimeWarning")
def test_cached_shooting_and_bf16_autocast():
    vqvae, prior = small_real_models()
    kw = dict(horizon=6, mode="prior_shooting", num_samples=32)
    states = torch.randn(3, 3)
    torch.manual_seed(2)
    a = LatentBeamPlanner(vqvae, prior, use_cache=True, **kw).plan(states)
    torch.manual_seed(2)
    b = LatentBeamPlanner(vqvae, prior, use_cache=False, **kw).plan(states)
    assert torch.equal(a["codes"], b["codes"])
    torch.testing.assert_close(a["objective"], b["objective"], rtol=1e-5, atol=1e-4)
    # bf16 autocast: full-precision outputs, close to the fp32 plan's decoded values
    fast = LatentBeamPlanner(vqvae, prior, horizon=6, autocast_dtype=torch.bfloat16)
    out = fast.plan(states)
    assert out["trajectory"]["action"].dtype == torch.float32
    exact = vqvae.decode_indices(out["codes"], states)
    torch.testing.assert_close(out["trajectory"]["action"], exact["action"], rtol=0.1, atol=0.5)
    with pytest.raises(ValueError, match="use_cache"):
        decoder, toy_prior = ood_problem()
        LatentBeamPlanner(decoder, toy_prior, horizon=2, use_cache=True)


@pytest.mark.parametrize("use_cache", [True, False])
def test_bf16_weight_models_plan_in_full_precision(use_cache):
    """Models cast to bfloat16 (the fast CPU setting): float32 outputs, the fp32 models' values."""
    vqvae, prior = small_real_models()
    fast_vq = copy.deepcopy(vqvae).to(torch.bfloat16)
    fast_prior = copy.deepcopy(prior).to(torch.bfloat16)
    states = torch.randn(3, 3)
    lp, _ = fast_prior.next_log_prob_step(None, states)
    assert lp.dtype == torch.float32  # normalised in float32: the likelihood term is x500
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(3))
    assert fast_prior.next_log_prob(torch.zeros(3, 0, dtype=torch.long), states).dtype == (
        torch.float32
    )
    planner = LatentBeamPlanner(
        fast_vq, fast_prior, horizon=6, beam_width=4, expansion=2, use_cache=use_cache
    )
    out = planner.plan(states)
    for key in ("action", "reward", "return_to_go", "observation"):
        assert out["trajectory"][key].dtype == torch.float32
    assert out["objective"].dtype == torch.float32 and out["log_prob"].dtype == torch.float32
    exact = vqvae.decode_indices(out["codes"], states)  # the fp32 models on the chosen codes
    torch.testing.assert_close(out["trajectory"]["action"], exact["action"], rtol=0.1, atol=0.3)
    torch.testing.assert_close(
        out["log_prob"], prior.log_prob(out["codes"], states), rtol=0.05, atol=0.3
    )
