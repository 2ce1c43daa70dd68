import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_goalplan.data import CorrelatedNoisePolicy, UniformRandomPolicy, make_policy


def _run(policy, batch, steps, is_init_at=()):
    td = TensorDict({"is_init": torch.ones(batch, 1, dtype=torch.bool)}, [batch])
    out = []
    for t in range(steps):
        td["is_init"] = torch.full((batch, 1), t == 0 or t in is_init_at)
        td = policy(td)
        out.append(td["_corr_noise"].clone())
    return torch.stack(out, 1)  # (batch, steps, dim)


def test_correlated_noise_stationary_statistics():
    # Wide bounds so that clipping does not bias the statistics of the filter.
    spec = Bounded(-100.0, 100.0, shape=(4,))
    std = torch.tensor([0.6, 0.6, 0.3, 0.3])
    beta = 0.5
    policy = CorrelatedNoisePolicy(spec, std=std.tolist(), beta=beta, seed=0)
    u = _run(policy, batch=2000, steps=60)[:, 20:]  # burn-in: (1 - beta)^20 ~ 1e-6
    # Implied by u_t = beta n_t + (1 - beta) u_{t-1}: std = sigma beta / sqrt(1 - (1-beta)^2),
    # lag-1 autocorrelation = 1 - beta.
    expected_std = std * beta / math.sqrt(1 - (1 - beta) ** 2)
    torch.testing.assert_close(policy.stationary_std, expected_std)
    # 80k correlated samples per dimension: std error ~0.5%; tolerance 3% relative.
    emp_std = u.reshape(-1, 4).std(0)
    assert torch.allclose(emp_std, expected_std, rtol=0.03), (emp_std, expected_std)
    x, y = u[:, 1:].reshape(-1, 4), u[:, :-1].reshape(-1, 4)
    xc, yc = x - x.mean(0), y - y.mean(0)
    corr = (xc * yc).mean(0) / (xc.std(0) * yc.std(0))
    # Standard error ~ (1 - rho^2) / sqrt(n_eff) ~ 0.004; tolerance 0.03 absolute.
    assert torch.allclose(corr, torch.full((4,), 1 - beta), atol=0.03), corr
    assert u.mean().abs() < 0.01


def test_correlated_noise_resets_at_is_init():
    spec = Bounded(-1e6, 1e6, shape=(2,))
    policy = CorrelatedNoisePolicy(spec, std=1.0, seed=1)
    batch = 4000
    is_init = torch.zeros(batch, 1, dtype=torch.bool)
    is_init[: batch // 2] = True
    td = TensorDict(
        {"is_init": is_init, "_corr_noise": torch.full((batch, 2), 1000.0)},
        [batch],
    )
    u = policy(td)["_corr_noise"]
    # restarted rows: u_0 = n_0 ~ N(0, 1) (init="noise"), no memory of the old state
    fresh = u[: batch // 2]
    assert fresh.abs().max() < 10
    assert abs(fresh.std().item() - 1.0) < 0.05
    # continuing rows: 0.5 * n + 0.5 * 1000
    assert torch.allclose(u[batch // 2 :], torch.full_like(u[batch // 2 :], 500.0), atol=10)
    # the stationary restart draws from the stationary law
    pol_s = CorrelatedNoisePolicy(spec, std=1.0, init="stationary", seed=1)
    td = TensorDict({"is_init": torch.ones(batch, 1, dtype=torch.bool)}, [batch])
    u = pol_s(td)["_corr_noise"]
    assert abs(u.std().item() - 1 / math.sqrt(3)) < 0.03


def test_correlated_noise_clipped_to_spec_and_seeded():
    spec = Bounded(torch.tensor([-1.0, -0.5]), torch.tensor([1.0, 0.2]), shape=(2,))
    policy = CorrelatedNoisePolicy(spec, std=[3.0, 3.0], seed=3)
    td = TensorDict({"is_init": torch.ones(64, 1, dtype=torch.bool)}, [64])
    for _ in range(5):
        td = policy(td)
        assert spec.is_in(td["action"])
        td["is_init"].zero_()
    a1 = CorrelatedNoisePolicy(spec, std=0.5, seed=7)(TensorDict(batch_size=[3]))["action"]
    a2 = CorrelatedNoisePolicy(spec, std=0.5, seed=7)(TensorDict(batch_size=[3]))["action"]
    assert torch.equal(a1, a2)


def test_correlated_noise_bad_arguments():
    spec = Bounded(-1.0, 1.0, shape=(4,))
    with pytest.raises(ValueError, match="4 dimensions"):
        CorrelatedNoisePolicy(spec, std=[0.1, 0.2])
    with pytest.raises(ValueError, match="beta"):
        CorrelatedNoisePolicy(spec, beta=0.0)
    with pytest.raises(ValueError, match="init"):
        CorrelatedNoisePolicy(spec, init="zeros")


def test_uniform_in_spec_and_covers_box():
    spec = Bounded(torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 3.0]), shape=(2,))
    a = UniformRandomPolicy(spec, seed=0)(TensorDict(batch_size=[10000]))["action"]
    assert spec.is_in(a)
    torch.testing.assert_close(a.mean(0), torch.tensor([0.0, 1.5]), atol=0.05, rtol=0)
    assert a[:, 1].min() < 0.01 and a[:, 1].max() > 2.99


def test_make_policy_in_env_rollout_and_serial_env():
    from torchrl.envs import SerialEnv

    from torchrl_goalplan.envs import make_env

    env = make_env("FetchReach-v4", seed=0, max_episode_steps=5)
    policy = make_policy("correlated_noise", env, std=0.6, seed=0)
    roll = env.rollout(12, policy, break_when_any_done=False)
    assert env.action_spec.is_in(roll["action"])
    # is_init at steps 0, 5, 10 -> filter restarts there
    assert roll["is_init"].squeeze(-1).nonzero().flatten().tolist() == [0, 5, 10]
    senv = SerialEnv(2, lambda: make_env("PointMaze_UMaze-v3", max_episode_steps=4))
    try:
        pol = make_policy("uniform", senv, seed=0)
        roll = senv.rollout(3, pol)
        assert roll["action"].shape == (2, 3, 2)
        assert senv.action_spec.is_in(roll["action"][:, 1])
    finally:
        senv.close()
    with pytest.raises(ValueError, match="Unknown policy"):
        make_policy("nope", env)


def test_policies_work_in_torchrl_collector():
    from torchrl.collectors import Collector

    from torchrl_goalplan.envs import make_env

    env = make_env("FetchReach-v4", seed=0, max_episode_steps=50)
    corr = {}
    for name in ("correlated_noise", "uniform"):
        policy = make_policy(name, env, std=0.3, seed=0)
        collector = Collector(env, policy, frames_per_batch=100, total_frames=200)
        try:
            batch = torch.cat([b.clone() for b in collector])
        finally:
            collector.shutdown()
        a = batch["action"]
        assert env.action_spec.is_in(a)
        same_ep = ~batch["is_init"][1:].squeeze(-1)
        x, y = a[1:][same_ep], a[:-1][same_ep]
        xc, yc = x - x.mean(0), y - y.mean(0)
        corr[name] = ((xc * yc).mean(0) / (xc.std(0) * yc.std(0))).mean().item()
    # the filter state survives the collector's step_mdp: lag-1 correlation ~0.5 vs ~0
    assert corr["correlated_noise"] > 0.3 and abs(corr["uniform"]) < 0.15, corr
