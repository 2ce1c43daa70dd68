"""OGBench's .npz datasets in and out: the three layouts, the goal conventions, visual files,
the "ogbench" registry entry, bad files, ``convert`` and a recipe on an .npz dataset_root.

Every file here is made by the tests (OGBench's server is not reachable); the round trips
through OGBench's own loader skip where ``ogbench`` does not import (the Python 3.13 set)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from torchrl_goalplan import compat
from torchrl_goalplan.cli import main
from torchrl_goalplan.compat import ogbench_error
from torchrl_goalplan.data import (
    FutureUniformGoals,
    GoalRelabelReplayBuffer,
    OGBenchDatasetError,
    convert_dataset,
    export_ogbench_dataset,
    load_lerobot_dataset,
    load_ogbench_dataset,
    make_replay_buffer,
    ogbench_achieved_goal,
)

MISSING = ogbench_error()
needs_ogbench = pytest.mark.skipif(MISSING is not None, reason=str(MISSING))
MAZE = "pointmaze-medium-navigate-v0"


def _raw(lengths=(4, 6, 3), obs_dim=2, act_dim=2, qpos_dim=None, seed=0, pixels=None):
    """OGBench's file layout: per trajectory its states (the last one a final state)."""
    rng = np.random.default_rng(seed)
    m = sum(lengths)
    if pixels:
        obs = rng.integers(0, 256, (m, pixels, pixels, 3), dtype=np.uint8)
    else:
        obs = rng.standard_normal((m, obs_dim)).astype(np.float32)
    terminals = np.zeros(m, np.float32)
    terminals[np.cumsum(lengths) - 1] = 1.0
    arrays = {
        "observations": obs,
        "actions": rng.uniform(-1, 1, (m, act_dim)).astype(np.float32),
        "terminals": terminals,
    }
    qpos_dim = obs_dim if qpos_dim is None else qpos_dim
    if qpos_dim:
        arrays["qpos"] = (
            obs[:, :qpos_dim].copy()
            if not pixels and qpos_dim <= obs_dim
            else rng.standard_normal((m, qpos_dim)).astype(np.float32)
        )
        arrays["qvel"] = rng.standard_normal((m, qpos_dim)).astype(np.float32)
    return arrays


def _save(path, **arrays):
    np.savez(path, **arrays)
    return path


def _regular(raw):
    """What ogbench.utils.load_dataset(compact_dataset=False) makes of a file, by hand."""
    end = raw["terminals"].astype(bool)
    keep = ~end
    moved = np.concatenate([raw["terminals"][1:], [1.0]]).astype(np.float32)
    out = {k: v[keep] for k, v in raw.items() if k != "terminals"}
    out["next_observations"] = raw["observations"][np.concatenate([[False], keep[:-1]])]
    out["terminals"] = moved[keep]
    return out


def _compact(raw):
    """What ogbench.utils.load_dataset(compact_dataset=True) makes of a file, by hand."""
    out = dict(raw)
    out["valids"] = 1.0 - raw["terminals"]
    nxt = np.concatenate([raw["terminals"][1:], [1.0]])
    out["terminals"] = np.minimum(raw["terminals"] + nxt, 1.0).astype(np.float32)
    return out


def _assert_same(a: TensorDict, b: TensorDict, skip=()):
    keys_a = {k for k in a.keys(True, True) if k not in skip}
    keys_b = {k for k in b.keys(True, True) if k not in skip}
    assert keys_a == keys_b
    for key in keys_a:
        assert a.get(key).dtype == b.get(key).dtype, key
        assert torch.equal(a.get(key), b.get(key)), key


# --------------------------------------------------------------------------- reading


def test_ogbench_file_becomes_transitions_with_episode_boundaries(tmp_path):
    raw = _raw(lengths=(4, 6, 3))
    data = load_ogbench_dataset(_save(tmp_path / f"{MAZE}.npz", **raw))
    assert data.batch_size == (3 + 5 + 2,)
    assert data["episode"].tolist() == [0] * 3 + [1] * 5 + [2] * 2
    assert data["step"].tolist() == [0, 1, 2, 0, 1, 2, 3, 4, 0, 1]
    assert data["episode"].dtype == data["step"].dtype == torch.int64
    rows = np.array([0, 1, 2, 4, 5, 6, 7, 8, 10, 11])  # the final states start no transition
    obs = torch.from_numpy(raw["observations"])
    assert torch.equal(data["observation"], obs[rows])
    assert torch.equal(data["next", "observation"], obs[rows + 1])
    assert torch.equal(data["action"], torch.from_numpy(raw["actions"])[rows])
    last = torch.zeros(10, 1, dtype=torch.bool)
    last[[2, 7, 9]] = True
    for key in ("done", "truncated"):
        assert torch.equal(data["next", key], last)
    assert not data["next", "terminated"].any()
    # OGBench's maze goal: the x-y; proprio the point's state; info keys, now and next
    assert torch.equal(data["achieved_goal"], data["observation"][:, :2])
    assert torch.equal(data["next", "achieved_goal"], data["next", "observation"][:, :2])
    assert torch.equal(data["proprio"], data["observation"])
    assert torch.equal(data["next", "qpos"], torch.from_numpy(raw["qpos"])[rows + 1])
    assert torch.equal(data["qvel"], torch.from_numpy(raw["qvel"])[rows])
    assert "qpos" not in load_ogbench_dataset(tmp_path / f"{MAZE}.npz", info_keys=False)


def test_layout_and_samplers_are_the_lerobot_loaders(tmp_path):
    """The same keys, dtypes and shapes as a LeRobot dataset of our collector, and the
    relabelling buffer and slice sampler take it."""
    from torchrl_goalplan.data import LeRobotWriter

    data = load_ogbench_dataset(_save(tmp_path / f"{MAZE}.npz", **_raw(lengths=(8, 8))))
    keys = ["observation", "achieved_goal", "proprio", "action"]
    episode = data[data["episode"] == 0].exclude("qpos", "qvel", ("next", "qpos"), ("next", "qvel"))
    with LeRobotWriter(tmp_path / "lr", episode[0], fps=10, task="t") as writer:
        writer.add_episode(episode)
    lerobot = load_lerobot_dataset(tmp_path / "lr")
    assert set(lerobot.keys(True, True)) == set(episode.keys(True, True))
    for key in [*keys, ("next", "done"), ("next", "truncated"), "episode", "step"]:
        assert lerobot[key].dtype == episode[key].dtype and lerobot[key].shape == episode[key].shape
    rb = GoalRelabelReplayBuffer(
        {FutureUniformGoals(): 1.0}, storage=LazyTensorStorage(data.shape[0]), batch_size=16
    )
    rb.extend(data)
    batch = rb.sample()
    assert batch["desired_goal"].shape == (16, 2)
    slices = make_replay_buffer(data, batch_size=8, slice_len=4).sample()
    assert slices["episode"].view(2, 4).unique(dim=1).shape[1] == 1


@pytest.mark.parametrize("layout", ["regular", "compact"])
def test_regular_and_compact_layouts_give_the_same_transitions(tmp_path, layout):
    raw = _raw(lengths=(5, 2, 7))
    expected = load_ogbench_dataset(_save(tmp_path / f"{MAZE}.npz", **raw))
    made = (_regular if layout == "regular" else _compact)(raw)
    data = load_ogbench_dataset(_save(tmp_path / f"{MAZE}-{layout}.npz", **made), task=MAZE)
    # the regular layout drops the final states, and their qpos / qvel with them
    skip = [("next", "qpos"), ("next", "qvel")] if layout == "regular" else []
    _assert_same(data, expected, skip=skip)
    assert load_ogbench_dataset(made, task=MAZE).batch_size == expected.batch_size  # a dict too


def test_export_then_load_is_identical(tmp_path):
    data = load_ogbench_dataset(_save(tmp_path / f"{MAZE}.npz", **_raw(lengths=(3, 9, 4))))
    out = export_ogbench_dataset(data, tmp_path / "out" / f"{MAZE}.npz")
    _assert_same(load_ogbench_dataset(out), data)
    f = np.load(out)
    assert sorted(f.files) == ["actions", "observations", "qpos", "qvel", "terminals"]
    assert f["terminals"].dtype == np.float32 and f["terminals"].sum() == 3
    # a collector-style dataset (goals, rewards, success): states and actions go through
    extra = data.clone()
    extra["desired_goal"] = torch.zeros(data.shape[0], 2)
    extra["next", "reward"] = torch.zeros(data.shape[0], 1)
    out2 = export_ogbench_dataset(extra.exclude("qpos", "qvel"), tmp_path / "plain.npz")
    back = load_ogbench_dataset(out2, task=MAZE)
    assert torch.equal(back["observation"], data["observation"])
    assert torch.equal(back["next", "observation"], data["next", "observation"])
    assert torch.equal(back["action"], data["action"])


def test_manipulation_goals_from_states_match_ogbench_oracle_from_qpos():
    """cube / scene / puzzle: the goal read from the state observation is OGBench's oracle
    representation computed from qpos and button_states (add_oracle_reps)."""
    rng = np.random.default_rng(0)
    m = 7
    center, scale = np.array([0.425, 0.0, 0.0]), 10.0
    # cube-double: observation 19 + 2 x 9, qpos 14 + 2 x 7
    qpos = rng.standard_normal((m, 28)).astype(np.float32)
    obs = rng.standard_normal((m, 37)).astype(np.float32)
    for i in range(2):
        obs[:, 19 + 9 * i : 22 + 9 * i] = (qpos[:, 14 + 7 * i : 17 + 7 * i] - center) * scale
    from_obs = ogbench_achieved_goal({"observations": obs}, "cube-double-play-v0")
    pix = rng.integers(0, 255, (m, 4, 4, 3), dtype=np.uint8)
    from_qpos = ogbench_achieved_goal(
        {"observations": pix, "qpos": qpos}, "visual-cube-double-play-v0"
    )
    np.testing.assert_allclose(from_obs, from_qpos, rtol=1e-6)
    assert from_obs.shape == (m, 6)
    # scene: cube (3), 2 buttons, drawer x 18, window x 15; qpos 14 + 7 + 2 + 1 + 1
    qpos = rng.standard_normal((m, 25)).astype(np.float32)
    buttons = rng.integers(0, 2, (m, 2))
    obs = rng.standard_normal((m, 40)).astype(np.float32)
    obs[:, 19:22] = (qpos[:, 14:17] - center) * scale
    for j in range(2):
        obs[:, 28 + 4 * j : 30 + 4 * j] = np.eye(2)[buttons[:, j]]
    obs[:, 36], obs[:, 38] = qpos[:, 23] * 18.0, qpos[:, 24] * 15.0
    info = {"qpos": qpos, "button_states": buttons}
    from_obs = ogbench_achieved_goal({"observations": obs}, "scene-play-v0")
    from_qpos = ogbench_achieved_goal({"observations": pix, **info}, "visual-scene-play-v0")
    np.testing.assert_allclose(from_obs, from_qpos, rtol=1e-6)
    assert from_obs.shape == (m, 7)
    # puzzle-3x3: the 9 button states
    buttons = rng.integers(0, 2, (m, 9))
    obs = rng.standard_normal((m, 19 + 36)).astype(np.float32)
    onehot = obs[:, 19:].reshape(m, 9, 4)
    onehot[:, :, :2] = np.eye(2)[buttons]
    obs[:, 19:] = onehot.reshape(m, 36)
    from_obs = ogbench_achieved_goal({"observations": obs}, "puzzle-3x3-play-v0")
    np.testing.assert_array_equal(from_obs, buttons.astype(np.float32))
    from_info = ogbench_achieved_goal(
        {"observations": pix, "button_states": buttons}, "visual-puzzle-3x3-play-v0"
    )
    np.testing.assert_array_equal(from_info, from_obs)


def test_cube_single_goal_is_the_env_adapters(tmp_path):
    raw = _raw(obs_dim=28, act_dim=5, qpos_dim=0)
    data = load_ogbench_dataset(_save(tmp_path / "cube-single-play-v0.npz", **raw))
    assert torch.equal(data["achieved_goal"], data["observation"][:, 19:22])  # obs[19:22]
    assert torch.equal(data["proprio"], data["observation"][:, :19])


def test_visual_dataset_pixels_round_trip(tmp_path):
    name = "visual-cube-single-play-v0"
    raw = _raw(lengths=(4, 5), act_dim=5, qpos_dim=21, pixels=16)
    data = load_ogbench_dataset(_save(tmp_path / f"{name}.npz", **raw))
    assert "observation" not in data.keys() and "proprio" not in data.keys()
    assert data["pixels"].dtype == torch.uint8 and data["pixels"].shape == (7, 16, 16, 3)
    assert torch.equal(data["next", "pixels"][0], torch.from_numpy(raw["observations"][1]))
    qpos = torch.from_numpy(raw["qpos"])
    goal = (qpos[:, 14:17] - torch.tensor([0.425, 0.0, 0.0])) * 10.0
    rows = torch.tensor([0, 1, 2, 4, 5, 6, 7])
    torch.testing.assert_close(data["achieved_goal"], goal[rows], rtol=1e-6, atol=1e-6)
    out = export_ogbench_dataset(data, tmp_path / "out" / f"{name}.npz")
    assert np.load(out)["observations"].dtype == np.uint8
    _assert_same(load_ogbench_dataset(out), data)


def test_package_task_uses_its_spec(tmp_path):
    """A task of the package's table that OGBench does not have: its spec's indices."""
    data = load_ogbench_dataset(
        _save(tmp_path / "FetchReach-v4.npz", **_raw(obs_dim=10, act_dim=4))
    )
    assert torch.equal(data["achieved_goal"], data["observation"][:, :3])


# --------------------------------------------------------------------------- OGBench's loader


@needs_ogbench
@pytest.mark.parametrize("compact", [False, True])
@pytest.mark.parametrize("visual", [False, True])
def test_export_ogbench_load_dataset_then_ours_is_identical(tmp_path, compact, visual):
    from ogbench.utils import load_dataset

    name = "visual-cube-single-play-v0" if visual else MAZE
    raw = _raw(lengths=(4, 5, 6), act_dim=5, qpos_dim=21, pixels=8) if visual else _raw((4, 5, 6))
    data = load_ogbench_dataset(_save(tmp_path / f"{name}.npz", **raw))
    out = export_ogbench_dataset(data, tmp_path / "out" / f"{name}.npz")
    ob_dtype = np.uint8 if visual else np.float32
    theirs = load_dataset(str(out), ob_dtype=ob_dtype, compact_dataset=compact, add_info=True)
    if not compact:  # OGBench's regular dict is our transitions, row for row
        key = "pixels" if visual else "observation"
        np.testing.assert_array_equal(theirs["observations"], data[key].numpy())
        np.testing.assert_array_equal(theirs["next_observations"], data["next", key].numpy())
        np.testing.assert_array_equal(theirs["actions"], data["action"].numpy())
        np.testing.assert_array_equal(theirs["terminals"], data["next", "done"][:, 0].numpy())
    if visual and not compact:  # its regular layout drops the final states' qpos
        with pytest.raises(OGBenchDatasetError, match="regular layout"):
            load_ogbench_dataset(theirs, task=name)
        return
    saved = _save(tmp_path / "theirs.npz", **theirs)
    skip = [] if compact else [("next", "qpos"), ("next", "qvel")]
    _assert_same(load_ogbench_dataset(saved, task=name), data, skip=skip)


@needs_ogbench
def test_our_reader_matches_ogbench_on_its_own_file(tmp_path):
    from ogbench.utils import load_dataset

    path = _save(tmp_path / f"{MAZE}.npz", **_raw((7, 3, 5)))
    theirs = load_dataset(str(path), compact_dataset=False, add_info=True)
    ours = load_ogbench_dataset(path)
    np.testing.assert_array_equal(theirs["observations"], ours["observation"].numpy())
    np.testing.assert_array_equal(theirs["next_observations"], ours["next", "observation"].numpy())
    np.testing.assert_array_equal(theirs["qpos"], ours["qpos"].numpy())


# --------------------------------------------------------------------------- registry


def test_registry_entry_reads_root_name_npz(tmp_path, monkeypatch):
    path = _save(tmp_path / f"{MAZE}.npz", **_raw())
    expected = load_ogbench_dataset(path)
    registry = compat.torchrl_dataset_registry()
    if registry is not None:  # torchrl 0.15: its own load_dataset knows "ogbench"
        from torchrl.data.datasets import load_dataset

        rb = load_dataset(f"ogbench:{MAZE}", root=tmp_path, batch_size=4)
        _assert_same(rb[:], expected)
        assert rb.sample().shape == (4,)
    rb = compat.load_dataset(f"ogbench:{MAZE}", root=str(tmp_path), batch_size=4)
    _assert_same(rb[:], expected)
    # torchrl 0.13 has no registry: compat's fallback
    monkeypatch.setattr(compat, "torchrl_dataset_registry", lambda: None)
    rb = compat.load_dataset(f"ogbench:{MAZE}", root=tmp_path, batch_size=4)
    _assert_same(rb[:], expected)
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        compat.load_dataset("ogbench:antmaze-large-navigate-v0", root=tmp_path)
    with pytest.raises(ValueError, match="registered prefixes"):
        compat.load_dataset("nope:x")


# --------------------------------------------------------------------------- bad files


def _listing(folder: Path):
    return sorted(p.name for p in folder.rglob("*"))


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: a.pop("observations"), "key 'observations' is missing"),
        (lambda a: a.pop("actions"), "key 'actions' is missing"),
        (lambda a: a.pop("terminals"), "key 'terminals' is missing"),
        (
            lambda a: a.update(actions=a["actions"][:-1]),
            "key 'actions' has .* lengths do not match",
        ),
        (lambda a: a.update(qpos=a["qpos"][:-2]), "key 'qpos' has .* lengths do not match"),
        (lambda a: a.update(terminals=np.zeros_like(a["terminals"])), "'terminals' never ends"),
        (lambda a: a["terminals"].__setitem__(-1, 0.0), "'terminals' never ends"),
        (lambda a: a["terminals"].__setitem__(0, 0.5), "'terminals' must hold one 0/1 flag"),
        (lambda a: a["observations"].__setitem__((1, 0), np.nan), "'observations' has NaN"),
        (lambda a: a.update(observations=a["observations"][:, :1]), "1-d states, the .* 2-d"),
        (lambda a: a.update(actions=np.zeros((13, 3), np.float32)), "3-d actions"),
    ],
)
def test_bad_files_name_the_file_and_the_key(tmp_path, change, match):
    arrays = _raw()
    change(arrays)
    path = _save(tmp_path / f"{MAZE}.npz", **arrays)
    before = _listing(tmp_path)
    with pytest.raises(OGBenchDatasetError, match=match) as err:
        load_ogbench_dataset(path)
    assert str(path) in str(err.value)
    with pytest.raises(OGBenchDatasetError):  # convert writes nothing
        convert_dataset(path, tmp_path / "lerobot")
    assert _listing(tmp_path) == before


def test_wrong_env_and_unreadable_files(tmp_path):
    path = _save(tmp_path / f"{MAZE}.npz", **_raw())
    with pytest.raises(OGBenchDatasetError, match="29-d ones: the file is not a antmaze"):
        load_ogbench_dataset(path, task="antmaze-medium-navigate-v0")
    with pytest.raises(OGBenchDatasetError, match="cannot tell the task"):
        load_ogbench_dataset(_save(tmp_path / "mystery.npz", **_raw()))
    with pytest.raises(OGBenchDatasetError, match="visual dataset"):
        load_ogbench_dataset(path, task="visual-pointmaze-medium-navigate-v0")
    text = tmp_path / f"{MAZE}-text.npz"
    text.write_text("not a zip")
    with pytest.raises(OGBenchDatasetError, match="not a readable .npz"):
        load_ogbench_dataset(text, task=MAZE)
    npy = tmp_path / "x.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(OGBenchDatasetError, match="not an .npz file"):
        load_ogbench_dataset(npy, task=MAZE)
    renamed = tmp_path / f"{MAZE}-npy.npz"
    npy.rename(renamed)
    with pytest.raises(OGBenchDatasetError, match="single .npy array"):
        load_ogbench_dataset(renamed, task=MAZE)
    with pytest.raises(FileNotFoundError):
        load_ogbench_dataset(tmp_path / "absent.npz")
    assert issubclass(OGBenchDatasetError, ValueError)


def test_export_never_overwrites_and_writes_nothing_on_error(tmp_path):
    data = load_ogbench_dataset(_save(tmp_path / f"{MAZE}.npz", **_raw()))
    target = tmp_path / "out.npz"
    target.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        export_ogbench_dataset(data, target)
    assert target.read_bytes() == b"keep me"
    export_ogbench_dataset(data, target, overwrite=True)
    _assert_same(load_ogbench_dataset(target, task=MAZE), data)
    before = _listing(tmp_path)
    broken = data.clone()
    broken["next", "observation"][0] += 1.0  # no longer the next step's observation
    with pytest.raises(ValueError, match="Transition 0"):
        export_ogbench_dataset(broken, tmp_path / "broken.npz")
    with pytest.raises(ValueError, match="must end in .npz"):
        export_ogbench_dataset(data, tmp_path / "out.npy")
    with pytest.raises(ValueError, match="no 'action'"):
        export_ogbench_dataset(data.exclude("action"), tmp_path / "noaction.npz")
    assert _listing(tmp_path) == before


# --------------------------------------------------------------------------- convert


def test_convert_both_directions_through_the_cli(tmp_path, capsys):
    src = _save(tmp_path / f"{MAZE}.npz", **_raw(lengths=(5, 4)))
    data = load_ogbench_dataset(src)
    folder = tmp_path / "lerobot"
    assert main(["convert", str(src), str(folder), "--fps", "20"]) == 0
    assert "converted" in capsys.readouterr().out
    lerobot = load_lerobot_dataset(folder, key_map=None)
    for key in ("observation", "achieved_goal", "action", ("next", "observation"), "episode"):
        assert torch.equal(lerobot[key], data[key])
    sidecar = json.loads((folder / "meta" / "torchrl_goalplan.json").read_text())
    assert sidecar["env"] == MAZE and sidecar["fps"] == 20
    back = tmp_path / "back.npz"
    assert main(["convert", str(folder), str(back)]) == 0
    _assert_same(load_ogbench_dataset(back, task=MAZE), data)
    # errors: one line naming the problem, exit status 2, nothing written
    before = _listing(tmp_path)
    for argv, message in [
        (["convert", str(src)], "usage: torchrl-goalplan convert SRC DST"),
        (["convert", str(src), str(folder)], "already exists"),
        (["convert", str(folder), str(back)], "already exists"),
        (["convert", str(tmp_path / "no.npz"), str(tmp_path / "x")], "does not exist"),
        (["convert", str(src), str(tmp_path / "y.npz")], "both .npz files"),
        (["convert", str(src), str(tmp_path / "z"), "--fps"], "--fps needs a value"),
        (["convert", str(src), str(tmp_path / "z"), "--fast"], "unknown option '--fast'"),
        (["convert", str(src), str(tmp_path / "z"), "--task", "cube-single-play-v0"], "28-d"),
    ]:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (argv, err)
    assert _listing(tmp_path) == before
    assert main(["convert", str(src), str(folder), "--overwrite"]) == 0


def test_convert_visual_file_keeps_every_frame(tmp_path):
    name = "visual-puzzle-3x3-play-v0"
    raw = _raw(lengths=(3, 4), act_dim=5, qpos_dim=0, pixels=8)
    raw["button_states"] = np.random.default_rng(1).integers(0, 2, (7, 9))
    data = load_ogbench_dataset(_save(tmp_path / f"{name}.npz", **raw))
    convert_dataset(tmp_path / f"{name}.npz", tmp_path / "lr")
    convert_dataset(tmp_path / "lr", tmp_path / "back.npz")
    _assert_same(load_ogbench_dataset(tmp_path / "back.npz", task=name), data)


# --------------------------------------------------------------------------- recipes


def _gcbc_argv(run, root, task):
    return [
        "train", "gcbc", "--run-dir", str(run), "--task", task, "--dataset-root", str(root),
        "--episode-steps", "10", "--steps", "20", "--log-every", "10", "--checkpoint-every", "20",
        "--batch-size", "32", "--cells", "32", "32", "--num-goals", "2", "--eval-envs", "2",
    ]  # fmt: skip


def test_gcbc_trains_on_an_npz_dataset_root(tmp_path, capsys):
    root = _save(tmp_path / "fetch.npz", **_raw(lengths=(12, 12, 12), obs_dim=10, act_dim=4))
    assert main(_gcbc_argv(tmp_path / "run", root, "FetchReach-v4")) == 0
    assert "| gcbc |" in capsys.readouterr().out
    assert not (tmp_path / "run" / "dataset").exists()  # nothing collected
    # the wrong env for the file, and a missing file: one line, exit 2
    assert main(_gcbc_argv(tmp_path / "run2", root, "push-v3")) == 2
    assert "the file is not a push-v3 dataset" in capsys.readouterr().err
    assert main(_gcbc_argv(tmp_path / "run3", tmp_path / "no.npz", "FetchReach-v4")) == 2
    assert "never collected" in capsys.readouterr().err


@needs_ogbench
def test_gcbc_trains_on_an_ogbench_maze_file(tmp_path, capsys):
    rng = np.random.default_rng(0)
    raw = _raw(lengths=(20, 20))
    raw["observations"] = rng.uniform(1, 20, raw["observations"].shape).astype(np.float32)
    root = _save(tmp_path / f"{MAZE}.npz", **raw)
    assert main(_gcbc_argv(tmp_path / "run", root, MAZE)) == 0
    assert "| gcbc |" in capsys.readouterr().out
