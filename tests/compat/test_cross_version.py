"""Datasets cross the dependency sets: written under one lock, read under every other.

The fixtures under ``tests/fixtures/lerobot_cross_version/`` were written by our
``LeRobotWriter`` under each lock (the folder names the lerobot release that wrote them); every
CI job reads all of them, with our loader and with the installed lerobot's own
``LeRobotDataset``.
"""

import shutil
import sys
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.data import collect_dataset, load_lerobot_dataset

sys.path.insert(0, str(Path(__file__).parents[1] / "fixtures"))
import lerobot_cross_version as fx  # noqa: E402

ROOTS = fx.fixture_roots()


def test_a_fixture_from_each_lock_is_checked_in():
    writers = {root.parent.name for root in ROOTS}
    # lerobot 0.4.4 is the Python 3.11 lock's, 0.7.1 the Python 3.12 / 3.13 locks'.
    assert {"lerobot-0.4.4", "lerobot-0.7.1"} <= writers, writers
    assert {root.name for root in ROOTS} == {"image", "video"}


@pytest.fixture(params=ROOTS, ids=[f"{r.parent.name}-{r.name}" for r in ROOTS])
def fixture_copy(request, tmp_path):
    # work on a copy: nothing a reader might cache lands in the checked-in folder
    return shutil.copytree(request.param, tmp_path / request.param.name), request.param.name


def test_fixture_loads_with_our_reader(fixture_copy):
    root, mode = fixture_copy
    data = load_lerobot_dataset(root)
    # no next images were stored: ("next", "pixels") is shifted in, each episode loses its
    # last frame
    ref = torch.cat([ep[:-1] for ep in fx.episodes(mode)])
    assert data.shape == ref.shape == (sum(fx.LENGTHS) - len(fx.LENGTHS),)
    for key in ref.keys(True, True):
        if key in ("pixels", ("next", "done"), ("next", "truncated")):
            continue
        assert data[key].dtype == ref[key].dtype, key
        assert torch.equal(data[key], ref[key]), key
    assert data["episode"].tolist() == [0] * 4 + [1] * 6
    assert data["step"].tolist() == list(range(4)) + list(range(6))
    pixels = torch.cat([ep["pixels"] for ep in fx.episodes(mode)])
    keep = torch.tensor([0, 1, 2, 3, 5, 6, 7, 8, 9, 10])
    assert data["pixels"].dtype == torch.uint8
    if mode == "image":  # PNG: lossless
        assert torch.equal(data["pixels"], pixels[keep])
        assert torch.equal(data["next", "pixels"], pixels[keep + 1])
    else:  # AV1: lossy, close on average
        err = (data["pixels"].float() - pixels[keep].float()).abs().mean()
        assert data["pixels"].shape == (10, 32, 32, 3) and err < 20, err


def test_fixture_loads_with_installed_lerobot(fixture_copy):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, mode = fixture_copy
    ds = LeRobotDataset("local/torchrl_goalplan", root=root, video_backend="pyav")
    assert len(ds) == sum(fx.LENGTHS) and ds.num_episodes == len(fx.LENGTHS)
    ref = torch.cat(fx.episodes(mode))
    item = ds[8]  # episode 1, step 3
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 3
    assert torch.equal(item["action"], ref["action"][8])
    assert torch.equal(item["observation.state"], ref["observation"][8])
    image = item["observation.image"]
    assert image.shape == (3, fx.IMAGE_SIZE[mode], fx.IMAGE_SIZE[mode])
    err = (image * 255 - ref["pixels"][8].permute(2, 0, 1).float()).abs().mean()
    assert err < (1 if mode == "image" else 20), err
    assert item["task"] == "fixture"


def test_collected_dataset_iterates_in_lerobot_dataloader(tmp_path):
    """Our collector's output is a plain LeRobot dataset: delta_timestamps and a DataLoader."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "umaze"
    collect_dataset(
        "PointMaze_UMaze-v3", root=root, num_episodes=3, episode_steps=6, seed=0, progress=False
    )
    ours = load_lerobot_dataset(root)
    dt = 1 / LeRobotDataset("local/torchrl_goalplan", root=root).fps
    ds = LeRobotDataset(
        "local/torchrl_goalplan",
        root=root,
        delta_timestamps={"action": [0.0, dt, 2 * dt], "observation.state": [-dt, 0.0]},
        video_backend="pyav",
    )
    assert len(ds) == 18
    # two worker processes, forked: torchrl sets the start method to "spawn" on import, and a
    # spawned worker imports torch, lerobot and the package again (about 35 s each on 2 loaded
    # cores, 2026-12-20), which tests nothing more about the dataset
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, shuffle=False, num_workers=2, multiprocessing_context="fork"
    )
    batches = list(loader)
    assert sum(b["action"].shape[0] for b in batches) == 18
    actions = torch.cat([b["action"] for b in batches])
    pad = torch.cat([b["action_is_pad"] for b in batches])
    state = torch.cat([b["observation.state"] for b in batches])
    state_pad = torch.cat([b["observation.state_is_pad"] for b in batches])
    assert actions.shape == (18, 3, 2) and state.shape == (18, 2, ours["observation"].shape[-1])
    step = ours["step"]
    for k in range(3):
        # a frame k steps ahead exists unless the episode ends first
        assert torch.equal(pad[:, k], step + k > 5)
        valid = ~pad[:, k]
        idx = torch.arange(18)[valid] + k
        assert torch.equal(actions[valid, k], ours["action"][idx])
    assert torch.equal(state_pad[:, 0], step == 0)
    assert torch.equal(state[:, 1], ours["observation"])
