import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_goalplan.compat import ogbench_error
from torchrl_goalplan.envs import (
    TASKS,
    TaskSpec,
    get_task,
    list_tasks,
    make_env,
    make_goal_env,
    register_task,
    success_fn,
)
from torchrl_goalplan.envs.goal_sets import _correlated_noise

OGBENCH_MISSING = ogbench_error()
#: every task of the table; the OGBench ones are skipped where ogbench does not import (3.13)
ALL_TASKS = [
    pytest.param(
        name,
        marks=pytest.mark.skipif(
            spec.family == "ogbench" and OGBENCH_MISSING is not None, reason=str(OGBENCH_MISSING)
        ),
    )
    for name, spec in TASKS.items()
]

KEYS = ("observation", "achieved_goal", "desired_goal", "proprio")
PIXEL_TASKS = ("FetchPush-v4", "PointMaze_UMaze-v3", "push-v3", "AntMaze_UMaze-v5")


def _check_keys(td, spec, pixels=False, size=64):
    for key in KEYS:
        for k in (key, ("next", key)):
            assert td[k].dtype == torch.float32, k
    assert td["observation"].shape[-1] == spec.obs_dim
    assert td["achieved_goal"].shape[-1] == spec.goal_dim
    assert td["desired_goal"].shape[-1] == spec.goal_dim
    assert td["proprio"].shape[-1] == spec.proprio_dim
    # the achieved goal and proprio are the slices the task table declares
    for prefix in ((), ("next",)):
        obs = td[(*prefix, "observation")]
        assert torch.equal(td[(*prefix, "achieved_goal")], obs[..., list(spec.achieved_indices)])
        assert torch.equal(td[(*prefix, "proprio")], obs[..., list(spec.proprio_indices)])
    assert td["action"].shape[-1] == spec.action_dim
    assert td["next", "reward"].dtype == torch.float32
    assert td["next", "reward"].shape[-1] == 1
    for k in ("success", "done", "terminated", "truncated"):
        assert td["next", k].dtype == torch.bool
        assert td["next", k].shape[-1] == 1
    assert "is_init" in td.keys()
    # reward is the 0/1 success and success is the task's threshold test
    assert torch.equal(td["next", "reward"], td["next", "success"].float())
    expected = success_fn(spec.name, td["next", "achieved_goal"], td["next", "desired_goal"])
    assert torch.equal(expected, td["next", "success"])
    if pixels:
        for k in ("pixels", "goal_pixels"):
            assert td[k].dtype == torch.uint8
            assert td[k].shape[-3:] == (size, size, 3)
    else:
        assert "pixels" not in td.keys()


def test_task_table_consistent():
    assert set(list_tasks()) == set(TASKS)
    for name, spec in TASKS.items():
        assert spec.name == name
        assert all(0 <= i < spec.obs_dim for i in spec.proprio_indices)
        assert spec.success_threshold > 0 and spec.max_episode_steps > 0
    assert get_task("reach-v3").success_threshold == 0.05
    assert get_task("push-v3").success_threshold == 0.05
    assert get_task("drawer-open-v3").success_threshold == 0.075
    assert get_task("FetchPush-v4").success_threshold == 0.05
    assert get_task("PointMaze_Medium-v3").success_threshold == 0.45
    # proprio never holds the Fetch block position (obs[3:6])
    assert not set(get_task("FetchPush-v4").proprio_indices) & {3, 4, 5}
    for name, spec in TASKS.items():
        assert len(spec.achieved_indices) == spec.goal_dim, name
        if spec.family == "metaworld" and spec.achieved_indices != (0, 1, 2):
            assert not set(spec.proprio_indices) & set(spec.achieved_indices), name
    # the goal tasks beyond the first nine
    for name in ("PointMaze_Large-v3", "AntMaze_UMaze-v5", "HandReach-v3", "push-wall-v3"):
        assert name in TASKS
    assert get_task("AntMaze_UMaze-v5").obs_dim == 29  # xy + the ant's 27-d state
    assert get_task("push-back-v3").resets == "native"
    assert get_task("push-v3").resets == "mbold"


def _spec(**overrides):
    base = dict(
        name="Toy-v0", family="fetch", env_id="FetchReach-v4", obs_dim=10, goal_dim=3,
        action_dim=4, proprio_indices=tuple(range(10)), success_threshold=0.05,
        max_episode_steps=50, achieved_goal="gripper position", achieved_indices=(0, 1, 2),
    )  # fmt: skip
    return TaskSpec(**{**base, **overrides})


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"family": "mujoco"}, "family must be one of"),
        ({"achieved_indices": (0, 1)}, "2 achieved_indices for a 3-d goal"),
        ({"achieved_indices": (8, 9, 10)}, "achieved_indices .* out of range"),
        ({"proprio_indices": (0, 11)}, "proprio_indices .* out of range"),
        ({"resets": "mbold"}, "resets='mbold' exists for"),
        ({"test_goal_method": "random_rollout"}, "needs Meta-World"),
        ({"success_threshold": 0.0}, "success_threshold must be > 0"),
    ],
)
def test_task_spec_refuses_inconsistent_declarations(overrides, match):
    with pytest.raises(ValueError, match=match):
        _spec(**overrides)


def test_register_task_adds_a_task_that_make_env_takes():
    spec = _spec(name="FetchReachLong-v4", max_episode_steps=7)
    register_task(spec)
    try:
        with pytest.raises(ValueError, match="already registered"):
            register_task(spec)
        with pytest.raises(ValueError, match="already registered"):
            register_task(_spec(name="FetchReach-v4"))
        env = make_env("FetchReachLong-v4", seed=0)
        td = env.rollout(20, break_when_any_done=False)
        # the spec's episode length, not FetchReach-v4's
        assert td["next", "truncated"].squeeze(-1).nonzero().flatten().tolist() == [6, 13]
        env.close()
    finally:
        del TASKS["FetchReachLong-v4"]


def test_generic_tasks_refuse_what_they_cannot_do():
    with pytest.raises(ValueError, match="family 'robotics'.*goal configuration"):
        make_env("HandReach-v3", from_pixels=True)
    with pytest.raises(ValueError, match="Meta-World's own resets"):
        make_env("push-wall-v3", hand_low=(0.0, 0.6, 0.05))
    env = make_goal_env(get_task("HandReach-v3"), seed=0)
    env.reset()
    with pytest.raises(NotImplementedError, match="no way to place"):
        env.place_achieved_goal(env.desired_goal)
    env.close()


def test_native_metaworld_goal_is_the_task_target():
    env = make_goal_env(get_task("push-back-v3"), seed=0)
    goals = []
    for _ in range(3):
        obs, _ = env.reset()
        np.testing.assert_allclose(obs["desired_goal"], env.env.unwrapped._target_pos, atol=1e-6)
        goals.append(obs["desired_goal"])
    # MT1 draws one of its 50 task variations per reset: the goals differ
    assert np.abs(goals[0] - goals[1]).max() > 1e-3 or np.abs(goals[1] - goals[2]).max() > 1e-3
    env.close()


def test_unknown_env_raises():
    with pytest.raises(ValueError, match="Known ids: .*push-v3"):
        make_env("NotAnEnv-v0")
    with pytest.raises(ValueError, match="reset parameters"):
        make_env("push-v3", not_a_param=1.0)


@pytest.mark.parametrize("name", ALL_TASKS)
def test_state_env_specs_and_keys(name):
    env = make_env(name, seed=0)
    check_env_specs(env)
    td = env.rollout(4)
    _check_keys(td, get_task(name))
    a = env.action_spec
    assert torch.all(a.space.low == -1) and torch.all(a.space.high == 1)
    env.close()


@pytest.mark.parametrize("name", PIXEL_TASKS)
def test_pixel_env_specs_and_goal_image(name):
    env = make_env(name, seed=0, from_pixels=True)
    check_env_specs(env)
    td = env.rollout(3)
    _check_keys(td, get_task(name), pixels=True)
    # the goal is away from the start: the goal image differs from the current image
    assert (td["pixels"][0].int() - td["goal_pixels"][0].int()).abs().sum() > 0
    # goal image is constant over the episode
    assert torch.equal(td["goal_pixels"][0], td["next", "goal_pixels"][-1])
    env.close()


@pytest.mark.parametrize("name", ["push-v3", "reach-v3", "FetchPush-v4", "PointMaze_UMaze-v3"])
def test_goal_rendering_restores_state_exactly(name):
    """A pixel env and a state env with the same seed produce identical observations."""
    a = make_goal_env(get_task(name), seed=5, from_pixels=True)
    b = make_goal_env(get_task(name), seed=5)
    oa, _ = a.reset()
    ob, _ = b.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        act = rng.uniform(-1, 1, size=get_task(name).action_dim).astype(np.float32)
        oa, *_ = a.step(act)
        ob, *_ = b.step(act)
    for key in KEYS:  # Meta-World / PointMaze: bit-exact; Fetch: equal up to ~1e-16 rounding
        np.testing.assert_allclose(oa[key], ob[key], rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", ALL_TASKS)
def test_success_threshold_flips(name):
    spec = get_task(name)
    env = make_goal_env(spec, seed=1)
    env.reset()
    zero = np.zeros(spec.action_dim, dtype=np.float32)
    if spec.family == "pointmaze":
        env.place_achieved_goal(env.achieved_goal())  # zero the ball velocity
    # the hand's zero action is a mid-range position target: let the fingers settle there
    # (OGBench's ant falls onto its legs after its reset's 5 random steps: let it land too)
    for _ in range(40 if spec.family == "robotics" or name.startswith("antmaze-") else 3):
        obs, *_ = env.step(zero)
    eps = 5e-3 if name in ("reach-v3", "FetchReach-v4") else 1e-3
    if name.startswith("antmaze-"):  # OGBench's ant slides ~2 mm per step under zero torques
        eps = 2e-2
    direction = np.zeros(spec.goal_dim)
    direction[0] = 1.0
    for offset, expected in (
        (spec.success_threshold - eps, 1.0),
        (spec.success_threshold + eps, 0.0),
    ):
        env.set_desired_goal(obs["achieved_goal"].astype(np.float64) + offset * direction)
        obs, reward, _, _, info = env.step(zero)
        assert reward == expected, (name, offset)
        assert info["is_success"] == bool(expected)


@pytest.mark.parametrize(
    "name", ["push-v3", "FetchPush-v4", "push-wall-v3", "AntMaze_UMaze-v5", "PointMaze_Large-v3"]
)
def test_placing_object_at_goal_succeeds(name):
    spec = get_task(name)
    env = make_goal_env(spec, seed=2)
    obs, _ = env.reset()
    assert np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]) > spec.success_threshold
    zero = np.zeros(spec.action_dim, dtype=np.float32)
    direction = np.zeros(spec.goal_dim)
    direction[1] = 1.0
    env.place_achieved_goal(env.desired_goal + (spec.success_threshold - 0.01) * direction)
    obs, reward, _, _, _ = env.step(zero)
    assert reward == 1.0
    env.place_achieved_goal(env.desired_goal + (spec.success_threshold + 0.01) * direction)
    obs, reward, _, _, _ = env.step(zero)
    assert reward == 0.0


@pytest.mark.parametrize("name", ["push-v3", "reach-v3", "FetchPush-v4", "PointMaze_Medium-v3"])
def test_reset_randomised_and_reproducible(name):
    def episodes(seed):
        env = make_env(name, seed=seed)
        out = []
        for _ in range(3):
            td = env.reset()
            out.append(torch.cat([td["achieved_goal"], td["desired_goal"], td["proprio"]]))
        env.close()
        return torch.stack(out)

    a, b, c = episodes(3), episodes(3), episodes(4)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)
    goal_dim = get_task(name).goal_dim
    starts, goals = a[:, :goal_dim], a[:, goal_dim : 2 * goal_dim]
    assert (starts[0] - starts[1]).abs().max() > 1e-3
    assert (goals[0] - goals[1]).abs().max() > 1e-3


def test_metaworld_push_random_policy_moves_object():
    env = make_goal_env(get_task("push-v3"), seed=123)
    rng = np.random.default_rng(1)
    moved = []
    for _ in range(20):
        obs, _ = env.reset()
        start = obs["achieved_goal"].copy()
        for a in _correlated_noise(rng, 30, np.array([0.6, 0.6, 0.3, 0.3]), 0.5):
            obs, *_ = env.step(a.astype(np.float32))
        moved.append(np.linalg.norm(obs["achieved_goal"] - start))
    frac = float(np.mean(np.array(moved) > 0.02))
    # 15% measured over 100 episodes, 10% over these 20 (docs/envs.md); 0% with the default reset
    assert frac >= 0.05, frac


def test_metaworld_push_reset_puck_rests_clear_of_the_gripper():
    # Regression: the puck used to be placed into the fingers in ~1/3 of resets, and the contact
    # solver then pushed it 1-7 cm under zero actions (so zero actions "reached" test goals).
    env = make_goal_env(get_task("push-v3"), seed=0)
    drifts = []
    for _ in range(20):
        obs, _ = env.reset()
        assert not env._puck_touches_robot()
        start = obs["achieved_goal"].copy()
        for _ in range(10):
            obs, *_ = env.step(np.zeros(4, dtype=np.float32))
        drifts.append(np.linalg.norm(obs["achieved_goal"] - start))
    assert max(drifts) < 0.02, drifts  # before the fix: 4-7 cm in 3 of 20 resets


def test_metaworld_episode_length_configurable():
    env = make_env("push-v3", seed=0, max_episode_steps=7)
    td = env.rollout(100, break_when_any_done=True)
    assert td.shape[0] == 7
    assert bool(td["next", "truncated"][-1]) and not bool(td["next", "truncated"][:-1].any())


def test_terminate_on_success():
    env = make_env("PointMaze_UMaze-v3", seed=0, terminate_on_success=True)
    adapter = env.base_env._env
    td = env.reset()
    adapter.set_desired_goal(adapter.achieved_goal())
    td = env.rand_step(td)
    assert bool(td["next", "terminated"]) and bool(td["next", "success"])


def test_serial_env_batch_keys():
    env = SerialEnv(2, lambda: make_env("FetchReach-v4", seed=0))
    td = env.rollout(3)
    assert td.batch_size == torch.Size([2, 3])
    _check_keys(td, get_task("FetchReach-v4"))
    env.close()


def test_parallel_env_batch_keys_and_test_goal_slices():
    from torchrl_goalplan.envs import generate_test_goals

    goals = generate_test_goals("PointMaze_UMaze-v3", 4, seed=0)
    goals["desired_goal"] += 0.05  # distinguishable from the seeded resets' own goals
    makers = [
        functools.partial(
            make_env, "PointMaze_UMaze-v3", test_goals=goals, test_goal_offset=i, test_goal_stride=2
        )
        for i in range(2)
    ]
    env = ParallelEnv(2, makers, mp_start_method="fork")
    td = env.rollout(3)
    assert td.batch_size == torch.Size([2, 3])
    _check_keys(td, get_task("PointMaze_UMaze-v3"))
    torch.testing.assert_close(td["desired_goal"][:, 0], goals["desired_goal"][:2])
    td = env.rollout(3)  # second reset of each worker: goals 2 and 3
    torch.testing.assert_close(td["desired_goal"][:, 0], goals["desired_goal"][2:])
    env.close()


def _rollout_with(env, actions):
    """Step ``env`` with the given ``[T, B, A]`` actions, resetting finished sub-envs."""
    out, td = [], env.reset()
    for action in actions:
        td["action"] = action
        transition, td = env.step_and_maybe_reset(td)
        out.append(transition.clone())
    return torch.stack(out, dim=1)


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("PointMaze_UMaze-v3", {"max_episode_steps": 6, "terminate_on_success": True}),
        pytest.param(
            "pointmaze-medium-navigate-v0",
            {"max_episode_steps": 6, "dataset_type": "navigate"},
            marks=pytest.mark.skipif(OGBENCH_MISSING is not None, reason=str(OGBENCH_MISSING)),
        ),
    ],
)
def test_batched_make_env_equals_a_serial_env_of_single_envs(name, kwargs):
    """``make_env(num_envs=N)`` (one vector env) gives the SerialEnv's episodes, bit for bit.

    Across partial resets (episodes of 6 steps, some ended early by success), with test goals
    sliced per sub-env as in the SerialEnv convention (offset ``i``, stride ``N``).
    """
    from torchrl_goalplan.envs import generate_test_goals

    n = 3
    goals = generate_test_goals("PointMaze_UMaze-v3", 12, seed=0) if "UMaze" in name else None
    batched = make_env(name, seed=7, num_envs=n, test_goals=goals, **kwargs)
    assert batched.batch_size == torch.Size([n])
    serial = SerialEnv(
        n,
        [
            functools.partial(
                make_env, name, seed=7 + i, test_goals=goals, test_goal_offset=i,
                test_goal_stride=n, **kwargs,
            )
            for i in range(n)
        ],
    )  # fmt: skip
    actions = torch.rand(20, n, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    got, want = _rollout_with(batched, actions), _rollout_with(serial, actions)
    assert set(got.keys(True, True)) == set(want.keys(True, True))
    for key in want.keys(True, True):
        assert torch.equal(got[key], want[key]), key
    _check_keys(got, get_task(name))
    assert int(got["next", "done"].sum()) >= n * 3  # several resets of every sub-env
    if goals is not None:  # each sub-env's first episode is its first test goal
        torch.testing.assert_close(got["desired_goal"][:, 0], goals["desired_goal"][:n])
    check_env_specs(batched)
    batched.close()
    serial.close()


def test_batched_make_env_refuses_a_bad_num_envs():
    with pytest.raises(ValueError, match="num_envs must be None or an int >= 1, got 0"):
        make_env("PointMaze_UMaze-v3", num_envs=0)
    one = make_env("PointMaze_UMaze-v3", seed=0, num_envs=1)  # an int: batched, even of one
    assert one.batch_size == torch.Size([1])
    assert one.rollout(2)["next", "success"].shape == (1, 2, 1)


def test_serial_pixel_envs_render_their_own_scene():
    """Several pixel envs in one process: each frame comes from its own scene (GL context)."""
    env = SerialEnv(
        2,
        [
            lambda: make_env("push-v3", seed=0, from_pixels=True),
            lambda: make_env("FetchReach-v4", seed=0, from_pixels=True),
        ],
    )
    td = env.rollout(2)
    ref_a = make_env("push-v3", seed=0, from_pixels=True).reset()
    ref_b = make_env("FetchReach-v4", seed=0, from_pixels=True).reset()
    assert torch.equal(td["pixels"][0, 0], ref_a["pixels"])
    assert torch.equal(td["pixels"][1, 0], ref_b["pixels"])
    assert torch.equal(td["goal_pixels"][0, 0], ref_a["goal_pixels"])
    assert td["pixels"].float().mean() > 10
    env.close()


def test_black_frame_is_rendered_again_then_refused(monkeypatch):
    """An all-black frame (a released GL context) is rendered once more; twice is an error."""
    env = make_env("reach-v3", seed=0, from_pixels=True)
    adapter = env.base_env._env
    env.reset()
    good = adapter.render()
    assert good.any()
    calls = []
    real = adapter.env.render

    def black_once():
        calls.append(1)
        return np.zeros_like(good) if len(calls) == 1 else real()

    monkeypatch.setattr(adapter.env, "render", black_once)
    np.testing.assert_array_equal(adapter.render(), good)  # the retry's frame
    assert len(calls) == 2
    monkeypatch.setattr(adapter.env, "render", lambda: np.zeros_like(good))
    with pytest.raises(RuntimeError, match="all-black frame twice"):
        adapter.render()
    env.close()


def test_closing_a_pixel_env_leaves_the_others_rendering():
    """A closed env's MuJoCo render context is freed in its own GL context, not in a live one.

    gymnasium's viewer ``close`` destroys its GL context but keeps its ``MjrContext``, which
    MuJoCo frees when it is garbage-collected, inside whichever context is current then. The
    test frees it by hand with a live env's context current, as a late collection would: the
    live env must keep rendering (before the fix, its frames turned black for good).
    """
    old = make_env("reach-v3", seed=0, from_pixels=True)
    assert old.reset()["pixels"].any()
    viewer = old.base_env._env.env.unwrapped.mujoco_renderer._get_viewer(render_mode="rgb_array")
    con = viewer.con
    old.close()
    live = make_env("reach-v3", seed=1, from_pixels=True)
    assert live.reset()["pixels"].any()  # its GL context is current now
    con.free()  # what garbage collection of the closed viewer does
    frames = live.rollout(3)["pixels"]
    assert bool(frames.flatten(1).any(-1).all())
    live.close()


def test_metaworld_env_with_cached_task_variations_equals_gymnasium_make():
    """make_goal_env builds Meta-World's MT1 env from task variations cached per (task, seed):
    the same env as gymnasium.make's, step for step, across resets that pick new variations."""
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    from torchrl_goalplan.envs.adapters.metaworld import _make_metaworld, _metaworld_tasks

    ref = gym.make("Meta-World/MT1", env_name="push-wall-v3", seed=5, disable_env_checker=True)
    hits = _metaworld_tasks.cache_info().hits
    envs = [_make_metaworld("push-wall-v3", 5), _make_metaworld("push-wall-v3", 5)]
    assert _metaworld_tasks.cache_info().hits >= hits + 1  # the second env reused the first's
    runs = []
    for env in (ref, *envs):
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=3)
        trajectory = [obs]
        for _ in range(3):  # each reset draws one of the 50 variations
            for _ in range(5):
                trajectory.append(env.step(rng.uniform(-1, 1, 4))[0])
            trajectory.append(env.reset()[0])
        runs.append(np.stack(trajectory))
        env.close()
    assert not np.array_equal(runs[0][0], runs[0][6])  # the variations differ
    np.testing.assert_array_equal(runs[1], runs[0])
    np.testing.assert_array_equal(runs[2], runs[0])
