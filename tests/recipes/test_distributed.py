"""Data-parallel training: torchrun on CPU (gloo) against the one-process run."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.distributed import (
    BatchSharder,
    ProcessInfo,
    current,
)
from torchrl_goalplan.recipes import train
from torchrl_goalplan.recipes.gcbc import GCBCConfig, GCBCRecipe
from torchrl_goalplan.training import rng_state, set_rng_state

sys.path.insert(0, str(Path(__file__).parent))
from test_engine import read_scalar  # noqa: E402


# ----------------------------------------------------------------------------- BatchSharder
def _sample():
    return torch.randint(0, 1000, (8,))


def test_ranks_split_the_one_process_batch_and_keep_their_own_streams():
    torch.manual_seed(0)
    start = rng_state()
    whole = [_sample() for _ in range(3)]  # a one-process run's batches
    parts = {}
    for rank in (0, 1):
        set_rng_state(start)
        sharder = BatchSharder(ProcessInfo(rank=rank, world_size=2))
        sharder.split_streams(seed=0, step=0)
        own = rng_state()
        parts[rank] = [sharder.draw(_sample) for _ in range(3)]
        # drawing never advanced the rank's own stream
        after = torch.rand(4)
        set_rng_state(own)
        assert torch.equal(after, torch.rand(4))
        parts[f"noise{rank}"] = after
    for k in range(3):
        assert torch.equal(torch.cat([parts[0][k], parts[1][k]]), whole[k])
    assert not torch.equal(parts["noise0"], parts["noise1"])  # independent noise per rank


def test_one_process_draw_is_the_sampler_itself():
    sharder = BatchSharder(ProcessInfo())
    torch.manual_seed(1)
    expected = _sample()
    torch.manual_seed(1)
    assert torch.equal(sharder.draw(_sample), expected)
    assert current() == ProcessInfo()


def test_a_batch_that_does_not_split_is_refused():
    sharder = BatchSharder(ProcessInfo(rank=0, world_size=3))
    sharder.split_streams(seed=0, step=0)
    with pytest.raises(ValueError, match="multiple of the world size"):
        sharder.draw(_sample)


def test_saved_rank_streams_come_back_for_the_same_world_size_only():
    states = []
    for rank in (0, 1):
        torch.manual_seed(5)
        BatchSharder(ProcessInfo(rank=rank, world_size=2)).split_streams(seed=0, step=7)
        torch.rand(3)  # the rank's stream moved on before the checkpoint
        states.append(rng_state())
    torch.manual_seed(5)
    BatchSharder(ProcessInfo(rank=1, world_size=2)).split_streams(0, 7, rank_states=states)
    assert torch.equal(torch.get_rng_state(), states[1]["torch"])
    torch.manual_seed(5)
    BatchSharder(ProcessInfo(rank=1, world_size=3)).split_streams(0, 7, rank_states=states)
    assert not torch.equal(torch.get_rng_state(), states[1]["torch"])  # derived afresh


# ------------------------------------------------------------ collectives on 2 gloo processes
def test_collectives_on_two_processes_reproduce_the_global_batch(tmp_path):
    from torchrl_goalplan.modules.trajectory_vqvae import VectorQuantizerEMA

    out_path = tmp_path / "rank0.pt"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        str(Path(__file__).parent / "_dist_worker.py"), str(out_path),
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = torch.load(out_path, weights_only=False)
    assert out["world_size"] == 2

    torch.manual_seed(0)
    x = torch.randn(16, 4)
    quantizer = VectorQuantizerEMA(num_codes=6, code_dim=4, dead_code_patience=None)
    quantizer.train()
    quantizer(x)
    torch.testing.assert_close(out["codebook"], quantizer.codebook, rtol=1e-5, atol=1e-6)

    lin = torch.nn.Linear(4, 1)
    torch.manual_seed(0)
    lin.reset_parameters()
    opt = torch.optim.SGD(lin.parameters(), lr=0.1)
    # the mean of the two shards' mean losses is the global mean loss (equal shards)
    lin(x).pow(2).mean().backward()
    norm = torch.nn.utils.clip_grad_norm_(lin.parameters(), 0.5)
    opt.step()
    torch.testing.assert_close(out["norm"], norm, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["weight"], lin.weight.detach(), rtol=1e-5, atol=1e-6)
    bn_means = [torch.nn.BatchNorm1d(4) for _ in range(2)]
    for r, bn in enumerate(bn_means):
        bn(x[r * 8 : (r + 1) * 8])
    torch.testing.assert_close(
        out["bn_mean"], (bn_means[0].running_mean + bn_means[1].running_mean) / 2
    )


# ------------------------------------------------------------------- torchrun, one recipe
_TINY = dict(
    num_episodes=6,
    episode_steps=20,
    steps=30,
    batch_size=64,
    cells=(32, 32),
    log_every=5,
    checkpoint_every=10,
    keep_checkpoints=5,
    num_goals=2,
    eval_envs=2,
)


def _flags(**kw):
    out = []
    for key, value in kw.items():
        out.append("--" + key.replace("_", "-"))
        out.extend(str(v) for v in value) if isinstance(value, tuple) else out.append(str(value))
    return out


def _actor(run_dir, step):
    state = torch.load(
        Path(run_dir) / "checkpoints" / f"step_{step:09d}.pt",
        map_location="cpu",
        weights_only=False,
    )
    return state, state["recipe"]["modules"]["actor"]


def test_torchrun_two_processes_equal_one_process_and_resume_on_another_world_size(tmp_path):
    """Steps 0-10 on 1 process, 10-20 on 2 (torchrun, gloo), 20-30 on 1 again: the parameters
    and the logged losses equal those of an uninterrupted one-process run at the same global
    batch (GCBC's loss draws nothing at random, so only float summation order differs)."""
    data = str(tmp_path / "data")
    ref = train(
        GCBCRecipe(GCBCConfig(run_dir=str(tmp_path / "ref"), dataset_root=data, **_TINY)),
        progress=False,
    )
    assert ref.step == 30
    run = str(tmp_path / "mixed")
    cfg = dict(run_dir=run, dataset_root=data, **_TINY)
    train(GCBCRecipe(GCBCConfig(**cfg)), progress=False, stop_after=10)

    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "torchrl_goalplan.cli", "train", "gcbc", "--stop-after", "10", *_flags(**cfg),
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "stopped at step 20 of 30" in proc.stdout  # printed by rank 0 only
    assert proc.stdout.count("stopped at step") == 1

    state, two = _actor(run, 20)
    assert state["world_size"] == 2 and len(state["rank_rng"]) == 2
    _, one = _actor(tmp_path / "ref", 20)
    assert two.keys() == one.keys()
    for key in one:
        torch.testing.assert_close(two[key], one[key], rtol=0, atol=1e-6, msg=key)

    # back to one process for steps 20-30
    train(GCBCRecipe(GCBCConfig(**cfg)), progress=False)
    _, last = _actor(run, 30)
    _, ref_last = _actor(tmp_path / "ref", 30)
    for key in ref_last:
        torch.testing.assert_close(last[key], ref_last[key], rtol=0, atol=1e-6, msg=key)
    mixed, single = read_scalar(run, "loss_actor"), read_scalar(tmp_path / "ref", "loss_actor")
    assert sorted(mixed) == sorted(single) == [5, 10, 15, 20, 25, 30]
    for step in single:  # windows 15 and 20: the mean of the two ranks' shard losses
        assert mixed[step] == pytest.approx(single[step], rel=1e-5), step


def test_evaluation_in_worker_processes_runs_the_same_episodes():
    from torchrl_goalplan.data import make_policy
    from torchrl_goalplan.envs import generate_test_goals
    from torchrl_goalplan.recipes.evaluation import evaluate_on_goals

    goals = generate_test_goals("FetchReach-v4", 4, seed=3)
    out = {
        parallel: evaluate_on_goals(
            "FetchReach-v4",
            goals,
            lambda env: make_policy("uniform", env, seed=0),
            num_envs=2,
            steps=10,
            policy_needs_env=True,
            parallel=parallel,
        )  # fmt: skip
        for parallel in (False, True)
    }
    assert out[True]["final_distance"].shape == (4,)
    assert torch.equal(out[True]["final_distance"], out[False]["final_distance"])
    assert torch.equal(out[True]["return"], out[False]["return"])
