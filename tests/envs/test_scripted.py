import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.data.collection.scripted import FetchScriptedExpert
from torchrl_goalplan.envs import make_env


def _success_rate(task, episodes, **kwargs):
    env = make_env(task, seed=0)
    policy = FetchScriptedExpert(task, generator=torch.Generator().manual_seed(0), **kwargs)
    wins = 0
    for _ in range(episodes):
        td = env.rollout(50, policy=policy)
        wins += bool(td["next", "success"][-1])
    return wins / episodes


def test_reach_expert_noiseless_succeeds():
    assert _success_rate("FetchReach-v4", 5) == 1.0


def test_push_expert_noiseless_succeeds_often():
    assert _success_rate("FetchPush-v4", 5) >= 0.6


def test_reach_expert_with_noise_and_epsilon():
    assert _success_rate("FetchReach-v4", 3, noise_std=0.2, epsilon=0.1) >= 0.6


def test_expert_batches_over_leading_dims():
    policy = FetchScriptedExpert("FetchPush-v4", noise_std=0.1, epsilon=0.5)
    td = TensorDict(
        {
            "observation": torch.randn(2, 3, 25),
            "achieved_goal": torch.randn(2, 3, 3),
            "desired_goal": torch.randn(2, 3, 3),
        },
        batch_size=[2, 3],
    )
    out = policy(td)
    assert out["action"].shape == (2, 3, 4)
    assert out["action"].abs().max() <= 1.0
    assert policy.in_keys == ["observation", "achieved_goal", "desired_goal"]
    assert policy.out_keys == ["action"]


def test_expert_rejects_bad_args():
    with pytest.raises(ValueError):
        FetchScriptedExpert("FetchSlide-v4")
    with pytest.raises(ValueError):
        FetchScriptedExpert("FetchPush-v4", noise_std=-1.0)
