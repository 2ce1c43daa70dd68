"""The mixed-quality reward-task dataset: SAC replay + random episodes, through LeRobot."""

import pytest
import torch

from torchrl_goalplan.agents import SACConfig, train_sac
from torchrl_goalplan.data.collection.reward_tasks import (
    collect_random_episodes,
    make_mixed_reward_dataset,
    make_reward_env,
)
from torchrl_goalplan.data.lerobot import load_lerobot_dataset, read_sidecar


def test_mixed_dataset_round_trip(tmp_path):
    sac = SACConfig(total_steps=150, init_random_steps=100, batch_size=16, hidden=16)
    res = make_mixed_reward_dataset(tmp_path / "ds", "Hopper-v5", sac=sac, random_episodes=3)
    data = load_lerobot_dataset(tmp_path / "ds")
    assert data.shape[0] == res.num_frames
    ep = data["episode"]
    n_eps = res.num_sac_episodes + res.num_random_episodes
    assert ep.unique().numel() == n_eps and res.num_random_episodes == 3
    # per-episode returns in collection order: the SAC replay first, then the random episodes
    returns = torch.zeros(n_eps).index_add_(0, ep - ep.min(), data["next", "reward"][:, 0])
    expected = torch.tensor(res.sac_returns + res.random_returns)
    torch.testing.assert_close(returns, expected, rtol=1e-5, atol=1e-4)
    assert res.mean_return == pytest.approx(float(expected.mean()), rel=1e-5)
    # TorchRL layout: done on every episode's last step only, next obs = following obs
    last = torch.ones_like(ep, dtype=torch.bool)
    last[:-1] = ep[1:] != ep[:-1]
    assert torch.equal(data["next", "done"][:, 0], last)
    same = ~last[:-1]
    torch.testing.assert_close(
        data["next", "observation"][:-1][same], data["observation"][1:][same]
    )
    # Hopper episodes of a random-ish policy end by falling (terminated), not by the time limit
    assert bool(data["next", "terminated"][last].any())
    assert not bool((data["next", "terminated"] & data["next", "truncated"]).any())
    side = read_sidecar(tmp_path / "ds")
    assert side["env"] == "Hopper-v5" and side["num_random_episodes"] == 3
    assert side["sac"]["total_steps"] == 150 and side["complete"] is True
    assert data["observation"].dtype == torch.float32 and data["action"].abs().max() <= 1.0


def test_sac_records_only_complete_episodes_and_validates():
    env = make_reward_env("InvertedPendulum-v5", seed=0)
    _, episodes = train_sac(env, SACConfig(total_steps=50, init_random_steps=50, hidden=8))
    assert episodes and all(bool(e["next", "done"][-1]) for e in episodes)
    assert all(not bool(e["next", "done"][:-1].any()) for e in episodes)
    assert sum(e.shape[0] for e in episodes) <= 50
    rand = collect_random_episodes(env, 2, max_steps=5)
    assert all(e.shape[0] <= 5 and bool(e["next", "done"][-1]) for e in rand)
    env.close()
    with pytest.raises(ValueError, match="total_steps"):
        SACConfig(total_steps=0)
    with pytest.raises(ValueError, match="init_random_steps"):
        SACConfig(init_random_steps=-1)
