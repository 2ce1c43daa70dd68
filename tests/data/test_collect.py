import json
import os
import subprocess
import sys

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_goalplan.data import (
    collect_dataset,
    load_lerobot_dataset,
    make_policy,
    read_sidecar,
)
from torchrl_goalplan.data.collection.collect import main


def _assert_equal_to(data, episodes):
    ref = torch.cat(episodes)
    assert data.batch_size == ref.batch_size
    for key in data.keys(True, True):
        if key in ("episode", "step"):
            continue
        assert data[key].dtype == ref[key].dtype, key
        assert torch.equal(data[key], ref[key]), key


def test_collect_serial_envs_round_trip(tmp_path):
    root = tmp_path / "fetch"
    res = collect_dataset(
        "FetchReach-v4",
        "correlated_noise",
        root=root,
        num_episodes=3,
        episode_steps=10,
        num_envs=2,
        seed=0,
        policy_kwargs={"std": [0.6, 0.6, 0.3, 0.3]},
        keep_episodes=True,
        progress=False,
    )
    assert (res.num_episodes, res.num_frames) == (3, 30)
    assert res.env_steps == 40  # two envs x 20 steps; the 4th episode is discarded
    data = load_lerobot_dataset(root)
    _assert_equal_to(data, res.episodes)
    assert data["episode"].tolist() == [0] * 10 + [1] * 10 + [2] * 10
    assert data["step"].tolist() == list(range(10)) * 3
    assert data["next", "truncated"].squeeze(-1).nonzero().flatten().tolist() == [9, 19, 29]
    # the two envs ran different episodes (seeds 0 and 1)
    assert not torch.equal(data["desired_goal"][0], data["desired_goal"][10])
    meta = read_sidecar(root)
    assert meta["env"] == "FetchReach-v4" and meta["policy"] == "correlated_noise"
    assert meta["complete"] and meta["num_episodes"] == 3 and meta["fps"] == 25
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["fps"] == 25 and info["total_episodes"] == 3


def test_collect_matches_plain_rollout(tmp_path):
    from torchrl_goalplan.envs import make_env

    res = collect_dataset(
        "PointMaze_UMaze-v3",
        "uniform",
        root=tmp_path / "maze",
        num_episodes=2,
        episode_steps=6,
        seed=3,
        progress=False,
    )
    env = make_env("PointMaze_UMaze-v3", seed=3, max_episode_steps=6)
    policy = make_policy("uniform", env, seed=3)
    ref = env.rollout(12, policy, break_when_any_done=False)
    data = load_lerobot_dataset(res.root)
    _assert_equal_to(data, [ref])


def test_collect_scripted_policy(tmp_path):
    res = collect_dataset(
        "FetchReach-v4",
        "scripted",
        root=tmp_path / "expert",
        num_episodes=1,
        episode_steps=20,
        policy_kwargs={"std": 0.1},
        progress=False,
    )
    data = load_lerobot_dataset(res.root)
    assert read_sidecar(res.root)["policy_kwargs"]["task"] == "FetchReach-v4"
    assert data["next", "success"][-1].item()  # the noisy expert still reaches the goal


def test_collect_pixels(tmp_path):
    res = collect_dataset(
        "FetchReach-v4",
        "correlated_noise",
        root=tmp_path / "px",
        num_episodes=2,
        episode_steps=3,
        from_pixels=True,
        next_images=True,
        keep_episodes=True,
        progress=False,
    )
    data = load_lerobot_dataset(res.root)
    assert data["pixels"].shape == (6, 64, 64, 3) and data["pixels"].dtype == torch.uint8
    _assert_equal_to(data, res.episodes)


class _FailingPolicy(TensorDictModuleBase):
    def __init__(self, inner, fail_at, exc):
        super().__init__()
        self.inner, self.fail_at, self.exc, self.calls = inner, fail_at, exc, 0
        self.in_keys, self.out_keys = inner.in_keys, inner.out_keys

    def forward(self, td):
        self.calls += 1
        if self.calls == self.fail_at:
            raise self.exc
        return self.inner(td)


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_interrupted_collection_is_loadable(tmp_path, exc):
    from torchrl_goalplan.envs import make_env

    env = make_env("PointMaze_UMaze-v3", seed=0, max_episode_steps=5)
    policy = _FailingPolicy(make_policy("uniform", env, seed=0), fail_at=13, exc=exc)
    root = tmp_path / "cut"
    with pytest.raises(type(exc)):
        collect_dataset(env, policy, root=root, num_episodes=5, progress=False)
    data = load_lerobot_dataset(root)  # two finished episodes of 5 steps, the third is lost
    assert data.shape == (10,) and data["episode"].unique().tolist() == [0, 1]
    meta = read_sidecar(root)
    assert meta["complete"] is False and meta["num_episodes"] == 2
    assert not list(root.rglob("*.png"))  # the unfinished episode left no temporary frames


def test_collect_refuses_existing_root(tmp_path, capsys):
    root = tmp_path / "exists"
    root.mkdir()
    (root / "file.txt").write_text("x")
    with pytest.raises(FileExistsError):
        collect_dataset("PointMaze_UMaze-v3", root=root, num_episodes=1, progress=False)
    argv = ["--env", "PointMaze_UMaze-v3", "--episodes", "1", "--root", str(root)]
    assert main(argv) == 2
    assert "already exists" in capsys.readouterr().err
    assert (root / "file.txt").read_text() == "x"


def test_cli_main_and_overwrite(tmp_path, capsys):
    root = tmp_path / "cli"
    argv = [
        "--env", "PointMaze_UMaze-v3", "--episodes", "2", "--episode-steps", "4",
        "--root", str(root), "--num-envs", "2", "--noise-std", "0.4", "--no-progress",
    ]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "wrote 2 episodes / 8 frames" in out[0]
    assert main(argv) == 2  # exists
    assert main(argv + ["--overwrite", "--policy", "uniform"]) == 0
    assert read_sidecar(root)["policy"] == "uniform"
    assert load_lerobot_dataset(root).shape == (8,)


def test_python_dash_m(tmp_path):
    root = tmp_path / "m"
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    args = "--env PointMaze_UMaze-v3 --episodes 1 --episode-steps 3 --no-progress --root"
    cmd = [sys.executable, "-m", "torchrl_goalplan.cli", "collect", *args.split(), str(root)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "found in sys.modules" not in proc.stderr  # no runpy warning
    assert "wrote 1 episodes / 3 frames" in proc.stdout
    assert load_lerobot_dataset(root).shape == (3,)


def test_collect_episodes_of_different_lengths(tmp_path):
    # CartPole terminates at random times: sub-envs finish their episodes asynchronously.
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import RandomPolicy

    def factory():
        return GymEnv("CartPole-v1")

    probe = factory()
    policy = RandomPolicy(probe.full_action_spec.expand(3))
    probe.close()
    res = collect_dataset(
        factory,
        policy,
        root=tmp_path / "cartpole",
        num_episodes=6,
        num_envs=3,
        seed=0,
        keep_episodes=True,
        progress=False,
    )
    lengths = [ep.shape[0] for ep in res.episodes]
    assert len(set(lengths)) > 1
    data = load_lerobot_dataset(res.root)
    _assert_equal_to(data, res.episodes)
    for ep in res.episodes:
        done = ep["next", "done"].squeeze(-1)
        assert done[-1] and not done[:-1].any()
        assert torch.equal(ep["next", "observation"][:-1], ep["observation"][1:])
    assert data["step"].tolist() == sum((list(range(n)) for n in lengths), [])


def test_collect_with_worker_processes_writes_one_complete_dataset(tmp_path):
    """ParallelEnv workers step the envs, one writer writes: every episode once, in order."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    kw = dict(
        num_episodes=5,
        episode_steps=10,
        num_envs=2,
        seed=0,
        policy_kwargs={"std": [0.6, 0.6, 0.3, 0.3]},
        keep_episodes=True,
        progress=False,
    )
    res = collect_dataset("FetchReach-v4", "correlated_noise", root=tmp_path / "par",
                          parallel=True, **kw)  # fmt: skip
    ref = collect_dataset("FetchReach-v4", "correlated_noise", root=tmp_path / "ser", **kw)
    assert (res.num_episodes, res.num_frames) == (5, 50)
    data = load_lerobot_dataset(res.root)
    _assert_equal_to(data, res.episodes)
    # contiguous indices: episode k holds rows 10k .. 10k + 9, steps 0 .. 9
    assert data["episode"].tolist() == [k for k in range(5) for _ in range(10)]
    assert data["step"].tolist() == list(range(10)) * 5
    # none duplicated: five different goals, and five different states after 5 noisy steps
    # (Fetch always starts the gripper at the same pose)
    assert torch.unique(data["desired_goal"][::10], dim=0).shape[0] == 5
    assert torch.unique(data["observation"][5::10], dim=0).shape[0] == 5
    # none lost or reordered: the same episodes as the in-process SerialEnv with the same seeds
    _assert_equal_to(data, ref.episodes)
    # lerobot's own reader agrees
    lr = LeRobotDataset("local/torchrl_goalplan", root=res.root, video_backend="pyav")
    assert (lr.num_episodes, lr.num_frames) == (5, 50)
    assert [int(lr[i]["episode_index"]) for i in (0, 9, 10, 49)] == [0, 0, 1, 4]
    torch.testing.assert_close(lr[23]["observation.state"], data["observation"][23])


@pytest.mark.parametrize(
    "name",
    ["PointMaze_Large-v3", "AntMaze_UMaze-v5", "reach-wall-v3", "push-wall-v3", "push-back-v3",
     "HandReach-v3"],
)  # fmt: skip
def test_tasks_beyond_the_first_nine_collect_load_and_relabel(tmp_path, name):
    """A task added to the table through its spec alone goes through the whole data path."""
    from torchrl.data import LazyTensorStorage

    from torchrl_goalplan.data import (
        FutureGeometricGoals,
        GoalRelabelReplayBuffer,
        ThresholdSuccess,
    )
    from torchrl_goalplan.envs import get_task, success_fn

    spec = get_task(name)
    root = tmp_path / name
    res = collect_dataset(
        name,
        "correlated_noise",
        root=root,
        num_episodes=2,
        episode_steps=8,
        seed=0,
        keep_episodes=True,
        progress=False,
    )
    data = load_lerobot_dataset(root)
    _assert_equal_to(data, res.episodes)
    assert data["observation"].shape == (16, spec.obs_dim)
    assert torch.equal(data["achieved_goal"], data["observation"][:, list(spec.achieved_indices)])
    rb = GoalRelabelReplayBuffer(
        {FutureGeometricGoals(0.3): 1.0},
        success_fn=ThresholdSuccess.for_task(name),
        storage=LazyTensorStorage(len(data)),
        batch_size=64,
    )
    rb.extend(data)
    batch = rb.sample()
    # relabelled goals are achieved goals of the same episode, at or after the step
    assert (batch["desired_goal"] != data["desired_goal"][batch["index"]]).any()
    expected = success_fn(name, batch["next", "achieved_goal"], batch["desired_goal"])
    assert torch.equal(batch["next", "reward"], expected.float())
