"""Goal relabelling on datasets collected from the real simulators and read back from LeRobot."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import LazyTensorStorage

from torchrl_goalplan.data import (
    ExactMatchSuccess,
    FutureGeometricGoals,
    GoalRelabeler,
    GoalRelabelReplayBuffer,
    ProprioNeighborGoals,
    ThresholdSuccess,
    collect_dataset,
    load_lerobot_dataset,
)
from torchrl_goalplan.envs import get_task


@pytest.fixture(scope="module")
def reach_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "reach"
    collect_dataset(
        "FetchReach-v4",
        "correlated_noise",
        root=root,
        num_episodes=4,
        episode_steps=12,
        num_envs=2,
        seed=3,
        from_pixels=True,
        next_images=True,
        progress=False,
    )
    return load_lerobot_dataset(root)


def test_default_success_matches_the_env(reach_data):
    # the relabeller's success test at the task's threshold agrees with what the env recorded
    success = ThresholdSuccess.for_task("FetchReach-v4")
    assert success.threshold == get_task("FetchReach-v4").success_threshold
    assert torch.equal(success(reach_data), reach_data["next", "success"])


def test_mbold_batch_on_real_data(reach_data):
    data = reach_data
    rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 0.5, ProprioNeighborGoals(2): 0.5},
        success_fn=ThresholdSuccess.for_task("FetchReach-v4"),
        terminate_on_success=True,
        storage=LazyTensorStorage(data.shape[0]),
        batch_size=200,
    )
    rb.extend(data)
    batch = rb.sample()
    sid, j = batch["goal_info", "strategy"], batch["goal_info", "index"]
    pos, neg = sid == 0, sid == 1
    assert pos.sum() == 100 and neg.sum() == 100
    ep = data["episode"]
    # positives: a later state of the same episode, read from ("next", "achieved_goal")
    assert (ep[j[pos]] == batch["episode"][pos]).all()
    assert (j[pos] >= batch["index"][pos]).all()
    assert torch.equal(batch["desired_goal"][pos], data["next", "achieved_goal"][j[pos]])
    # negatives: another episode, read from the current achieved goal
    assert (ep[j[neg]] != batch["episode"][neg]).all()
    assert torch.equal(batch["desired_goal"][neg], data["achieved_goal"][j[neg]])
    # success and termination recomputed with the task's threshold
    dist = (batch["next", "achieved_goal"] - batch["desired_goal"]).norm(dim=-1)
    expected = dist <= get_task("FetchReach-v4").success_threshold
    assert torch.equal(batch["next", "success"].squeeze(-1), expected)
    assert torch.equal(batch["next", "terminated"].squeeze(-1), expected)


def test_image_goals_are_dataset_frames(reach_data):
    data = reach_data
    relabeler = GoalRelabeler(
        {FutureGeometricGoals(0.3): 1.0},
        goal_keys={"desired_goal": "achieved_goal", "goal_pixels": "pixels"},
        success_fn=ExactMatchSuccess(achieved_key=("next", "pixels"), goal_key="goal_pixels"),
    )
    idx = torch.arange(data.shape[0])
    out = relabeler(data, idx)
    j = out["goal_info", "index"]
    assert out["goal_pixels"].dtype == torch.uint8 and out["goal_pixels"].shape[-3:] == (64, 64, 3)
    assert torch.equal(out["goal_pixels"], data["next", "pixels"][j])
    # a goal one step ahead is exactly the next frame, so exact matching counts it as reached
    one_step = out["goal_info", "offset"] == 1
    assert out["next", "success"].squeeze(-1)[one_step].all()
