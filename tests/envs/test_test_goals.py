import numpy as np
import pytest
import torch

from torchrl_goalplan.envs import (
    generate_test_goals,
    get_task,
    load_test_goals,
    make_env,
    save_test_goals,
)


@pytest.fixture(scope="module")
def push_goals():
    return generate_test_goals("push-v3", 3, seed=0)


def test_generation_is_deterministic(push_goals):
    # push goals need many random rollouts each (few move the puck): 2 + 1 goals, not 4 + 2
    again = generate_test_goals("push-v3", 2, seed=0)
    other = generate_test_goals("push-v3", 1, seed=1)
    assert (push_goals[:2] == again).all()
    assert not torch.equal(push_goals["desired_goal"][:1], other["desired_goal"])
    assert push_goals["reset_seed"].dtype == torch.int64
    assert push_goals["desired_goal"].shape == (3, 3)
    # MBOLD-style push goals: the puck moved farther than the threshold in the rollout
    moved = (push_goals["desired_goal"] - push_goals["start_achieved_goal"]).norm(dim=-1)
    assert bool((moved > get_task("push-v3").success_threshold).all())


@pytest.mark.parametrize("name", ["FetchPush-v4", "PointMaze_UMaze-v3", "reach-v3"])
def test_generation_other_families(name):
    goals = generate_test_goals(name, 2, seed=3)
    assert goals["desired_goal"].shape == (2, get_task(name).goal_dim)
    assert (goals == generate_test_goals(name, 2, seed=3)).all()


def test_unknown_method_raises():
    with pytest.raises(ValueError, match="method"):
        generate_test_goals("push-v3", 1, seed=0, method="nope")
    with pytest.raises(ValueError, match="Meta-World"):
        generate_test_goals("FetchPush-v4", 1, seed=0, method="random_rollout")


def test_save_load_roundtrip_and_overwrite(tmp_path, push_goals):
    path = tmp_path / "goals.pt"
    save_test_goals(push_goals, path, task="push-v3")
    loaded = load_test_goals(path, task="push-v3")
    assert (loaded == push_goals).all()
    with pytest.raises(FileExistsError):
        save_test_goals(push_goals, path, task="push-v3")
    save_test_goals(push_goals[:2], path, task="push-v3", overwrite=True)
    assert load_test_goals(path).batch_size == (2,)
    with pytest.raises(ValueError, match="task"):
        load_test_goals(path, task="reach-v3")


def test_load_missing_or_corrupt(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_test_goals(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable"):
        load_test_goals(bad)
    other = tmp_path / "other.pt"
    torch.save({"something": 1}, other)
    with pytest.raises(ValueError, match="not a test-goal file"):
        load_test_goals(other)


def test_resets_use_test_goals_with_offset_and_stride(push_goals):
    env = make_env("push-v3", test_goals=push_goals, test_goal_offset=1, test_goal_stride=2)
    for k, idx in enumerate([1, 0, 2]):  # 1, 3, 5 wrap around the 3 goals
        td = env.reset()
        torch.testing.assert_close(td["desired_goal"], push_goals["desired_goal"][idx])
        torch.testing.assert_close(
            td["achieved_goal"], push_goals["start_achieved_goal"][idx], atol=1e-6, rtol=0
        )
        assert not bool(td["success"]), k


def test_test_goal_image_is_rendered_from_goal_state(push_goals):
    env = make_env("push-v3", from_pixels=True, test_goals=push_goals)
    td = env.reset()
    assert td["goal_pixels"].dtype == torch.uint8
    assert (td["goal_pixels"].int() - td["pixels"].int()).abs().sum() > 0
    # replaying the goal's rollout reaches the same image as goal_pixels
    adapter = env.base_env._env
    adapter.data.qpos[:] = push_goals["goal_qpos"][0].numpy()
    adapter.data.qvel[:] = push_goals["goal_qvel"][0].numpy()
    import mujoco

    mujoco.mj_forward(adapter.model, adapter.data)
    np.testing.assert_array_equal(adapter.render(), td["goal_pixels"].numpy())


def test_fetch_test_goals_override_goal():
    goals = generate_test_goals("FetchReach-v4", 2, seed=0)
    goals["desired_goal"] += 0.01  # not what the seeded reset would sample
    env = make_env("FetchReach-v4", test_goals=goals, test_goal_offset=1)
    td = env.reset()
    torch.testing.assert_close(td["desired_goal"], goals["desired_goal"][1])
