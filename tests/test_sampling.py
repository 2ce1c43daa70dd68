"""The package's one correlated-noise filter (``torchrl_goalplan._sampling``) and its users."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_goalplan._sampling import (
    correlated_noise_filter_matrix,
    correlated_noise_start_scale,
    correlated_noise_step,
    filter_correlated_noise,
)
from torchrl_goalplan.data import CorrelatedNoisePolicy
from torchrl_goalplan.envs.goal_sets import _correlated_noise
from torchrl_goalplan.planners import CorrelatedNoiseSampler


@pytest.mark.parametrize("start", ["noise", "zero", "stationary"])
@pytest.mark.parametrize("beta", [0.3, 0.5, 1.0])
def test_step_and_matrix_forms_agree(start, beta):
    """The step form (policies, test goals) and the matrix form (CEM) are one filter."""
    white = torch.randn(3, 40, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    steps, u = [], None
    for t in range(white.shape[1]):
        u = correlated_noise_step(white[:, t], beta, u, start=start)
        steps.append(u)
    matrix = filter_correlated_noise(white, beta, start=start)
    torch.testing.assert_close(matrix, torch.stack(steps, 1), rtol=1e-12, atol=1e-12)
    c = correlated_noise_start_scale(beta, start)
    torch.testing.assert_close(matrix[:, 0], c * white[:, 0])


def test_start_scales_and_stationary_law():
    assert correlated_noise_start_scale(0.5, "noise") == 1.0
    assert correlated_noise_start_scale(0.5, "zero") == 0.5
    assert correlated_noise_start_scale(0.5, "stationary") == pytest.approx(1 / math.sqrt(3))
    # the stationary start leaves the marginal std constant from the first step on
    white = torch.randn(20000, 30, 1, generator=torch.Generator().manual_seed(1))
    u = filter_correlated_noise(white, 0.5, start="stationary")
    std = u.std(0).squeeze(-1)
    torch.testing.assert_close(std, torch.full_like(std, 1 / math.sqrt(3)), atol=0.02, rtol=0)


def test_restart_mask_restarts_only_where_true():
    prev = torch.full((2, 3), 4.0)
    noise = torch.ones(2, 3)
    u = correlated_noise_step(noise, 0.5, prev, restart=torch.tensor([[True], [False]]))
    torch.testing.assert_close(u, torch.tensor([[1.0] * 3, [2.5] * 3]))


def test_refusals_name_the_argument():
    with pytest.raises(ValueError, match="beta"):
        correlated_noise_filter_matrix(4, 0.0)
    with pytest.raises(ValueError, match="start"):
        correlated_noise_step(torch.ones(2), 0.5, start="white")
    with pytest.raises(ValueError, match="init"):
        CorrelatedNoisePolicy(Bounded(-1.0, 1.0, shape=(2,)), init="white")


def test_users_share_the_filter():
    """CEM's sampler, the collection policy and the test goals give the filter's numbers."""
    white = torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(
        CorrelatedNoiseSampler(0.5).filter(white), filter_correlated_noise(white, 0.5)
    )
    # the policy: draws n_t from its generator, scales by std, filters, clips
    std = torch.tensor([0.6, 0.3])
    policy = CorrelatedNoisePolicy(Bounded(-1.0, 1.0, shape=(2,)), std=std, init="zero", seed=3)
    gen = torch.Generator().manual_seed(3)
    td = TensorDict({"is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    u = None
    for _ in range(6):
        td = policy(td)
        td["is_init"].zero_()
        u = correlated_noise_step(torch.randn(5, 2, generator=gen) * std, 0.5, u, start="zero")
        torch.testing.assert_close(td["action"], u.clamp(-1.0, 1.0))
    # MBOLD's test-goal rollouts: the filter from rest in float64 on NumPy's draws
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    actions = _correlated_noise(rng_a, 25, np.array([0.6, 0.3]), 0.5)
    white64 = torch.from_numpy(rng_b.normal(0.0, [0.6, 0.3], size=(25, 2)))
    expected = filter_correlated_noise(white64, 0.5, start="zero").clamp(-1.0, 1.0).numpy()
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-12)
