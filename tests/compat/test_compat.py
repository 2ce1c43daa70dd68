"""The compatibility layer: every TorchRL feature we rely on works on the installed set."""

import importlib

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, PrioritizedSampler

from torchrl_goalplan import compat
from torchrl_goalplan.data import (
    FutureGeometricGoals,
    GoalRelabelReplayBuffer,
    make_replay_buffer,
)


def _episodes(n=200, horizon=10):
    return TensorDict(
        {
            "observation": torch.arange(n, dtype=torch.float32)[:, None].expand(n, 3).clone(),
            "achieved_goal": torch.randn(n, 2),
            "desired_goal": torch.zeros(n, 2),
            "action": torch.randn(n, 2),
            "episode": torch.arange(n) // horizon,
            "next": {
                "achieved_goal": torch.randn(n, 2),
                "observation": torch.randn(n, 3),
                "reward": torch.zeros(n, 1),
                "done": (torch.arange(n) % horizon == horizon - 1)[:, None],
            },
        },
        [n],
    )


def test_versions_lists_the_bridged_packages():
    v = compat.versions()
    assert set(v) == {"torch", "torchrl", "tensordict", "lerobot", "numpy"}
    assert v["torch"].split("+")[0] == torch.__version__.split("+")[0]
    assert all(x != "not installed" for x in v.values())


def test_prioritized_extension_loads_on_this_set():
    # Every lock in requirements/ ships a torch / torchrl pair whose C++ extension loads: if this
    # fails, the set is broken for every user who asks for prioritized sampling.
    assert compat.prioritized_sampling_error() is None
    compat.check_prioritized_sampling()


def _top_index_share(rb, hot, draws=20):
    hits = total = 0
    for _ in range(draws):
        batch = rb.sample()
        hits += int((batch["index"] == hot).sum())
        total += batch.shape[0]
    return hits / total


def test_make_replay_buffer_prioritized_follows_priorities():
    rb = make_replay_buffer(_episodes(), batch_size=64, prioritized=True, alpha=1.0, beta=0.4)
    assert isinstance(rb._sampler, PrioritizedSampler)
    batch = rb.sample()
    assert "priority_weight" in batch.keys() and batch["index"].shape == (64,)
    priority = torch.full((200,), 1e-3)
    priority[17] = 1e3
    rb.update_priority(torch.arange(200), priority)
    # with alpha = 1, index 17 holds ~99.98% of the mass
    assert _top_index_share(rb, 17) > 0.95
    weights = rb.sample()["priority_weight"]
    assert torch.isfinite(weights).all() and (weights > 0).all()


def test_make_replay_buffer_prioritized_slices_stay_inside_episodes():
    rb = make_replay_buffer(_episodes(), batch_size=40, slice_len=5, prioritized=True)
    batch = rb.sample()
    assert batch["episode"].view(8, 5).unique(dim=1).shape[1] == 1
    assert "priority_weight" in batch.keys()


def test_make_replay_buffer_rejects_sampler_and_prioritized():
    with pytest.raises(ValueError, match="either `sampler` or `prioritized=True`"):
        make_replay_buffer(
            _episodes(), batch_size=8, sampler=PrioritizedSampler(200, 0.6, 0.4), prioritized=True
        )


def test_goal_relabel_buffer_with_prioritized_sampler():
    n = 200
    rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 1.0},
        storage=LazyTensorStorage(n),
        sampler=PrioritizedSampler(n, alpha=1.0, beta=0.4),
        batch_size=32,
    )
    rb.extend(_episodes(n))
    priority = torch.full((n,), 1e-3)
    priority[42] = 1e3
    rb.update_priority(torch.arange(n), priority)
    batch = rb.sample()
    assert (batch["index"] == 42).float().mean() > 0.9
    # relabelled goals are the achieved goals of the same episode
    assert batch["goal_info"].shape == (32,)


def _broken_extension(monkeypatch):
    real = importlib.import_module

    def fake(name, *args, **kwargs):
        if name == "torchrl._torchrl":
            raise ImportError("undefined symbol: _ZN3c104cuda9SetDeviceEi")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(compat.importlib, "import_module", fake)


def test_broken_extension_gives_an_error_that_names_the_fix(monkeypatch):
    _broken_extension(monkeypatch)
    message = compat.prioritized_sampling_error()
    assert message is not None
    v = compat.versions()
    assert f"torch {v['torch']}" in message and f"torchrl {v['torchrl']}" in message
    assert "undefined symbol" in message and "lock-py312.txt" in message
    with pytest.raises(compat.PrioritizedSamplingUnavailableError, match="matching pair"):
        make_replay_buffer(_episodes(), batch_size=8, prioritized=True)
    with pytest.raises(compat.PrioritizedSamplingUnavailableError):
        GoalRelabelReplayBuffer(
            {FutureGeometricGoals(0.3): 1.0},
            storage=LazyTensorStorage(10),
            sampler=PrioritizedSampler(10, 0.6, 0.4),
        )
    # uniform sampling is unaffected
    assert make_replay_buffer(_episodes(), batch_size=8).sample().shape == (8,)


def test_batched_embed_images_restores_lerobot():
    names = [m for m in compat._EMBED_IMAGES_MODULES]
    before = {}
    for name in names:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        if hasattr(module, "embed_images"):
            before[name] = module.embed_images
    assert before, "no lerobot module exposes embed_images: the writer's speed-up is lost"
    with compat.lerobot_batched_embed_images():
        for name in before:
            assert importlib.import_module(name).embed_images is compat._embed_images_batched
    for name, original in before.items():
        assert importlib.import_module(name).embed_images is original
