import json
import shutil

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_goalplan.data import (
    DEFAULT_KEY_MAP,
    LeRobotDatasetError,
    LeRobotWriter,
    load_lerobot_dataset,
    make_policy,
    make_replay_buffer,
)

SCHEMA_KEYS = {
    "observation",
    "achieved_goal",
    "desired_goal",
    "proprio",
    "action",
    "episode",
    "step",
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "success"),
    ("next", "observation"),
    ("next", "achieved_goal"),
    ("next", "desired_goal"),
    ("next", "proprio"),
}


def _rollouts(env, n_episodes, steps, seed=0):
    policy = make_policy("correlated_noise", env, std=0.6, seed=seed)
    return [env.rollout(steps, policy, break_when_any_done=False) for _ in range(n_episodes)]


def _write(root, episodes, **kwargs):
    with LeRobotWriter(root, episodes[0][0], fps=10, task="test", **kwargs) as writer:
        for ep in episodes:
            writer.add_episode(ep)
    return writer


def _assert_matches(data, episodes, skip=()):
    ref = torch.cat(episodes)
    assert data.batch_size == ref.batch_size
    for key in data.keys(True, True):
        if key in ("episode", "step") or key in skip:
            continue
        assert data[key].dtype == ref[key].dtype, key
        assert torch.equal(data[key], ref[key]), key
    lengths = [ep.shape[0] for ep in episodes]
    assert data["episode"].tolist() == sum(([i] * n for i, n in enumerate(lengths)), [])
    assert data["step"].tolist() == sum((list(range(n)) for n in lengths), [])
    assert data["episode"].dtype == data["step"].dtype == torch.int64


def _tiny_episode(steps=4, dim=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(steps + 1, dim, generator=g)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": torch.rand(steps, 2, generator=g),
            ("next", "observation"): obs[1:],
            ("next", "reward"): torch.rand(steps, 1, generator=g),
            ("next", "done"): done,
            ("next", "terminated"): torch.zeros(steps, 1, dtype=torch.bool),
            ("next", "truncated"): done.clone(),
        },
        [steps],
    )


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "ds"
    _write(root, [_tiny_episode(seed=i) for i in range(3)])
    return root


@pytest.fixture
def tiny_copy(tiny_root, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(tiny_root, dst)
    return dst


# ----------------------------------------------------------------- round trips with make_env


@pytest.mark.parametrize("name", ["FetchReach-v4", "PointMaze_UMaze-v3"])
def test_state_round_trip_exact(tmp_path, name):
    from torchrl_goalplan.envs import make_env

    env = make_env(name, seed=0, max_episode_steps=10)
    episodes = _rollouts(env, 3, 10)
    _write(tmp_path / "ds", episodes)
    data = load_lerobot_dataset(tmp_path / "ds")
    assert set(data.keys(True, True)) == SCHEMA_KEYS
    _assert_matches(data, episodes)
    assert data["next", "done"].shape == (30, 1)
    assert data["next", "truncated"][9::10].all() and not data["next", "terminated"].any()
    # memmap storage gives the same data
    mm = load_lerobot_dataset(tmp_path / "ds", storage="memmap", scratch_dir=tmp_path / "mm")
    assert mm.is_memmap() and (mm == data).all()
    # lerobot itself reads what we wrote
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    lr = LeRobotDataset("local/torchrl_goalplan", root=tmp_path / "ds", video_backend="pyav")
    assert len(lr) == 30 and torch.equal(lr[13]["action"], data["action"][13])
    assert lr[13]["task"] == "test"
    # episode selection keeps original indices
    sub = load_lerobot_dataset(tmp_path / "ds", episodes=[2])
    assert sub["episode"].unique().tolist() == [2] and torch.equal(
        sub["action"], data["action"][20:]
    )


def test_pixels_image_mode_round_trip_exact(tmp_path):
    from torchrl_goalplan.envs import make_env

    env = make_env("FetchReach-v4", seed=0, from_pixels=True, max_episode_steps=4)
    episodes = _rollouts(env, 2, 4)
    _write(tmp_path / "with_next", episodes, next_images=True)
    data = load_lerobot_dataset(tmp_path / "with_next")
    assert data["pixels"].dtype == torch.uint8 and data["pixels"].shape == (8, 64, 64, 3)
    _assert_matches(data, episodes)
    assert torch.equal(data["goal_pixels"], torch.cat(episodes)["goal_pixels"])
    assert ("next", "goal_pixels") not in data.keys(True)  # per-episode constant: not shifted
    # without next images: ("next", "pixels") is shifted in, each episode's last frame dropped
    _write(tmp_path / "no_next", episodes)
    shifted = load_lerobot_dataset(tmp_path / "no_next")
    assert shifted.shape == (6,)
    keep = torch.tensor([0, 1, 2, 4, 5, 6])
    _assert_matches(
        shifted, [ep[:3] for ep in episodes], skip={("next", "truncated"), ("next", "done")}
    )
    assert torch.equal(shifted["next", "pixels"], torch.cat(episodes)["next", "pixels"][keep])
    assert shifted["next", "truncated"].squeeze(-1).tolist() == [False, False, True] * 2
    assert shifted["next", "done"].squeeze(-1).tolist() == [False, False, True] * 2
    skipped = load_lerobot_dataset(tmp_path / "no_next", missing_next="skip")
    assert skipped.shape == (8,) and ("next", "pixels") not in skipped.keys(True)


def test_video_mode_loads_with_right_shapes(tmp_path):
    from torchrl_goalplan.envs import make_env

    env = make_env("PointMaze_UMaze-v3", seed=0, from_pixels=True, max_episode_steps=6)
    episodes = _rollouts(env, 2, 6)
    _write(tmp_path / "vid", episodes, image_mode="video", next_images=True)
    info = json.loads((tmp_path / "vid" / "meta" / "info.json").read_text())
    assert info["features"]["observation.image"]["dtype"] == "video"
    data = load_lerobot_dataset(tmp_path / "vid")
    ref = torch.cat(episodes)
    assert data["pixels"].shape == data["next", "pixels"].shape == (12, 64, 64, 3)
    assert data["pixels"].dtype == torch.uint8
    # lossy codec: close on average, exact for the low-dim keys
    err = (data["pixels"].float() - ref["pixels"].float()).abs().mean()
    assert err < 20, err
    assert torch.equal(data["observation"], ref["observation"])


def test_several_data_files_memory_and_memmap(tmp_path):
    episodes = [_tiny_episode(seed=i) for i in range(4)]
    for ep in episodes:
        frames = torch.randint(0, 255, (5, 8, 8, 3), dtype=torch.uint8)
        ep["pixels"], ep["next", "pixels"] = frames[:-1], frames[1:]
    writer = LeRobotWriter(tmp_path / "multi", episodes[0][0], next_images=True)
    # one parquet file per episode
    writer._dataset.meta.update_chunk_settings(data_files_size_in_mb=1e-6)
    for ep in episodes:
        writer.add_episode(ep)
    writer.finalize()
    assert len(list((tmp_path / "multi" / "data").rglob("*.parquet"))) == 4
    data = load_lerobot_dataset(tmp_path / "multi")
    _assert_matches(data, episodes)
    mm = load_lerobot_dataset(tmp_path / "multi", storage="memmap", scratch_dir=tmp_path / "s")
    assert mm.is_memmap() and (mm == data).all()
    sub = load_lerobot_dataset(tmp_path / "multi", episodes=[1, 3])
    assert torch.equal(sub["pixels"], torch.cat([episodes[1], episodes[3]])["pixels"])


def test_video_refuses_tiny_frames(tmp_path):
    ep = _tiny_episode()
    ep["pixels"] = torch.zeros(4, 16, 16, 3, dtype=torch.uint8)
    with pytest.raises(ValueError, match="below"):
        LeRobotWriter(tmp_path / "v", ep[0], image_mode="video")
    assert not (tmp_path / "v").exists()


# ----------------------------------------------------------------- foreign datasets


def _foreign_dataset(root, *, with_done=True, steps=5, episodes=2):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "observation.images.cam": {
            "dtype": "image",
            "shape": (3, 32, 32),
            "names": ["channels", "height", "width"],
        },
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    }
    if with_done:
        features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("other/tool", fps=5, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(episodes):
        for t in range(steps):
            frame = {
                "observation.state": rng.normal(size=3).astype(np.float32),
                "observation.images.cam": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                "action": rng.normal(size=2).astype(np.float32),
                "next.reward": np.array([t], np.float32),
                "task": "pick",
            }
            if with_done:
                frame["next.done"] = np.array([t == steps - 1])
            frames.append({k: v.copy() if hasattr(v, "copy") else v for k, v in frame.items()})
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return frames


pytestmark_foreign = pytest.mark.filterwarnings("ignore:Converting input from bool:RuntimeWarning")

FOREIGN_MAP = {
    "observation.state": "observation",
    "observation.images.cam": "pixels",
    "action": "action",
    "next.reward": ("next", "reward"),
    "next.done": ("next", "done"),
}


@pytestmark_foreign
def test_foreign_lerobot_dataset_with_key_map(tmp_path):
    frames = _foreign_dataset(tmp_path / "f")
    with pytest.raises(KeyError, match="observation.images.cam"):
        load_lerobot_dataset(tmp_path / "f", key_map={**FOREIGN_MAP, "observation.proprio": "p"})
    data = load_lerobot_dataset(tmp_path / "f", key_map=FOREIGN_MAP)
    # next observations shifted within episodes: 2 episodes x (5 - 1) transitions
    assert data.shape == (8,)
    keep = [0, 1, 2, 3, 5, 6, 7, 8]
    obs = torch.from_numpy(np.stack([f["observation.state"] for f in frames]))
    img = torch.from_numpy(np.stack([f["observation.images.cam"] for f in frames]))
    assert torch.equal(data["observation"], obs[keep])
    assert torch.equal(data["next", "observation"], obs[[k + 1 for k in keep]])
    assert data["pixels"].dtype == torch.uint8 and data["pixels"].shape == (8, 32, 32, 3)
    assert torch.equal(data["pixels"], img[keep])
    assert torch.equal(data["next", "pixels"], img[[k + 1 for k in keep]])
    assert data["next", "truncated"].squeeze(-1).tolist() == [False] * 3 + [True] + [False] * 3 + [
        True
    ]
    assert torch.equal(data["next", "done"], data["next", "truncated"])
    assert not data["next", "terminated"].any()
    assert data["step"].tolist() == [0, 1, 2, 3] * 2
    rb = make_replay_buffer(data, batch_size=4, slice_len=2)
    assert rb.sample().shape == (4,)


@pytestmark_foreign
def test_foreign_dataset_without_done(tmp_path):
    _foreign_dataset(tmp_path / "f", with_done=False, steps=4)
    kmap = {k: v for k, v in FOREIGN_MAP.items() if k != "next.done"}
    data = load_lerobot_dataset(tmp_path / "f", key_map=kmap, missing_next="skip")
    assert data.shape == (8,)
    assert data["next", "done"].squeeze(-1).tolist() == [False, False, False, True] * 2
    assert torch.equal(data["next", "truncated"], data["next", "done"])
    assert data["next", "done"].dtype == torch.bool


# ----------------------------------------------------------------- overwrite / errors


def test_overwrite_refusal(tmp_path, tiny_copy):
    ep = _tiny_episode()
    with pytest.raises(FileExistsError, match="overwrite"):
        LeRobotWriter(tiny_copy, ep[0])
    assert (tiny_copy / "meta" / "info.json").exists()
    _write(tiny_copy, [ep], overwrite=True)
    assert load_lerobot_dataset(tiny_copy).shape == (4,)
    other = tmp_path / "not_a_dataset"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(LeRobotDatasetError, match="Refusing"):
        LeRobotWriter(other, ep[0], overwrite=True)
    assert (other / "precious.txt").read_text() == "keep me"


def test_error_missing_root_and_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_lerobot_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LeRobotDatasetError, match="not a LeRobot dataset"):
        load_lerobot_dataset(tmp_path / "empty")
    assert not (tmp_path / "nope").exists()  # reading never creates folders


def test_error_malformed_info(tiny_copy):
    (tiny_copy / "meta" / "info.json").write_text('{"codebase_version": "v3.0", "fps": ')
    with pytest.raises(LeRobotDatasetError, match="not valid JSON"):
        load_lerobot_dataset(tiny_copy)


def test_error_old_version(tiny_copy):
    path = tiny_copy / "meta" / "info.json"
    info = json.loads(path.read_text())
    info["codebase_version"] = "v2.1"
    path.write_text(json.dumps(info))
    with pytest.raises(LeRobotDatasetError, match="v2.1"):
        load_lerobot_dataset(tiny_copy)


def test_error_truncated_parquet(tiny_copy):
    path = tiny_copy / "data" / "chunk-000" / "file-000.parquet"
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(LeRobotDatasetError, match="file-000.parquet"):
        load_lerobot_dataset(tiny_copy)


def test_error_key_map_lists_available(tiny_root):
    with pytest.raises(KeyError) as err:
        load_lerobot_dataset(tiny_root, key_map={"observation.images.top": "pixels"})
    assert "observation.images.top" in str(err.value) and "observation.state" in str(err.value)


def test_error_empty_dataset(tmp_path):
    ep = _tiny_episode()
    writer = LeRobotWriter(tmp_path / "e", ep[0])
    writer.finalize()
    with pytest.raises(LeRobotDatasetError, match="empty"):
        load_lerobot_dataset(tmp_path / "e")


def test_error_nan(tmp_path):
    ep = _tiny_episode()
    ep["observation"][2, 1] = float("nan")
    _write(tmp_path / "n", [ep])
    with pytest.raises(LeRobotDatasetError, match="observation.state.*NaN"):
        load_lerobot_dataset(tmp_path / "n")
    assert load_lerobot_dataset(tmp_path / "n", check_finite=False).shape == (4,)


def test_error_wrong_shape(tiny_copy):
    path = tiny_copy / "meta" / "info.json"
    info = json.loads(path.read_text())
    info["features"]["observation.state"]["shape"] = [4]
    path.write_text(json.dumps(info))
    with pytest.raises(LeRobotDatasetError, match="observation.state.*shape"):
        load_lerobot_dataset(tiny_copy)


def test_error_unknown_episode(tiny_root):
    with pytest.raises(KeyError, match="not in the dataset"):
        load_lerobot_dataset(tiny_root, episodes=[7])


def test_default_key_map_names_conventions():
    assert DEFAULT_KEY_MAP["observation.state"] == "observation"
    assert DEFAULT_KEY_MAP["next.observation.proprio"] == ("next", "proprio")


def test_replay_buffer_no_copy(tiny_root):
    data = load_lerobot_dataset(tiny_root)
    rb = make_replay_buffer(data, batch_size=5)
    assert len(rb) == 12
    batch = rb.sample()
    assert batch.shape == (5,) and ("next", "observation") in batch.keys(True)
    assert rb.storage._storage is data
