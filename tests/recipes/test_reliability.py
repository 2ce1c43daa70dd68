"""What a run survives (docs/reliability.md): one writer, signals, dead agents, broken files."""

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_goalplan.cli import main as cli_main
from torchrl_goalplan.recipes import ConfigError, RunDirError, restore, train
from torchrl_goalplan.recipes.engine import NonFiniteLossError, check_device
from torchrl_goalplan.runs import LOCK_NAME, RunInUseError, RunLock
from torchrl_goalplan.training import CheckpointError, checkpoints, load_checkpoint

sys.path.insert(0, str(Path(__file__).parent))
from toy_recipe import ToyConfig, ToyRecipe  # noqa: E402

TOY = Path(__file__).parent / "toy_recipe.py"
HOLD_LOCK = (
    "import sys, time; from torchrl_goalplan.runs import RunLock; "
    "RunLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(120)"
)


def _toy(run, steps, **kw):
    kw.setdefault("log_every", 5)
    kw.setdefault("checkpoint_every", 20)
    return ToyRecipe(ToyConfig(run_dir=str(run), steps=steps, **kw))


def _params(recipe):
    return [p.detach().clone() for p in recipe.actor.parameters()]


def _csv_rows(run):
    """Every logged row but the timings, per scalar file, in file order."""
    folder = Path(run) / "logs" / "scalars"
    return {
        p.name: p.read_text().splitlines()
        for p in sorted(folder.glob("*.csv"))
        if p.name != "updates_per_second.csv"
    }


def _hold_lock_in_another_process(run):
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(run)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


# ------------------------------------------------------------------------------ one writer
def test_a_second_writer_is_refused_and_a_dead_holders_lock_is_taken_over(tmp_path):
    run = tmp_path / "run"
    holder = _hold_lock_in_another_process(run)
    try:
        with pytest.raises(RunInUseError) as err:
            train(_toy(run, 10), progress=False)
        message = str(err.value)
        assert str(run) in message and f"pid {holder.pid}" in message
        assert socket.gethostname() in message
        assert not (run / "checkpoints").exists()  # nothing was written
        # eval refuses the same way, with one line and status 2
        (run / "config.yaml").write_text("recipe: toy\n")
        assert cli_main(["eval", str(run)]) == 2
    finally:
        holder.kill()
        holder.wait()
    (run / "config.yaml").unlink()
    with pytest.warns(UserWarning, match=f"taking over the lock of pid {holder.pid}"):
        recipe = train(_toy(run, 10), progress=False)
    assert recipe.step == 10
    assert not (run / LOCK_NAME).exists()  # released when train returned


def test_a_lock_of_another_host_is_refused_until_it_goes_stale(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    lock = run / LOCK_NAME
    lock.write_text(
        json.dumps({"host": "node-17", "pid": 4242, "started": time.time(), "command": "x"})
    )
    with pytest.raises(RunInUseError, match="pid 4242 on host node-17"):
        RunLock(run).acquire()
    old = time.time() - 3600
    os.utime(lock, (old, old))  # its holder stopped refreshing it an hour ago
    with pytest.warns(UserWarning, match="last refreshed"), RunLock(run):
        assert RunLock.holder(run).pid == os.getpid()
    assert not lock.exists()


def test_a_garbled_lock_file_is_never_removed(tmp_path):
    (tmp_path / LOCK_NAME).write_text("not json")
    with pytest.raises(RunInUseError, match="is not a lock"):
        RunLock(tmp_path).acquire()
    assert (tmp_path / LOCK_NAME).read_text() == "not json"


def test_the_lock_is_refreshed_while_held(tmp_path):
    with RunLock(tmp_path, heartbeat=0.05, stale_after=1.0):
        first = (tmp_path / LOCK_NAME).stat().st_mtime_ns
        time.sleep(0.3)
        assert (tmp_path / LOCK_NAME).stat().st_mtime_ns > first


# ------------------------------------------------------------------------------ preemption
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted toy run: 300 steps, logs every 7, checkpoints every 70."""
    run = tmp_path_factory.mktemp("ref") / "run"
    subprocess.run([sys.executable, str(TOY), str(run), "300", "7", "70"], check=True)
    return run


def _train_until_logged(run, rows, sig):
    """Start the toy run, send ``sig`` once ``rows`` log rows exist; return the process."""
    proc = subprocess.Popen(
        [sys.executable, str(TOY), str(run), "300", "7", "70"], stderr=subprocess.PIPE, text=True
    )
    csv = run / "logs" / "scalars" / "loss_actor.csv"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if csv.is_file() and len(csv.read_text().splitlines()) >= rows:
            proc.send_signal(sig)
            break
        time.sleep(0.005)
    proc.wait(timeout=120)
    return proc


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_the_current_step_and_the_resume_is_bit_for_bit(
    tmp_path, reference, sig
):
    run = tmp_path / "run"
    proc = _train_until_logged(run, 12, sig)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal")
    assert proc.returncode == 128 + sig, proc.stderr.read()
    message = proc.stderr.read()
    assert f"stopped by {signal.Signals(sig).name} at step" in message
    assert "run the same command again to resume" in message
    stopped_at = int(message.split("at step ")[1].split(";")[0])
    assert checkpoints(run / "checkpoints")[-1].name == f"step_{stopped_at:09d}.pt"
    assert stopped_at >= 12 * 7  # the update in flight finished: no step was lost
    assert not (run / LOCK_NAME).exists()
    subprocess.run([sys.executable, str(TOY), str(run), "300", "7", "70"], check=True)
    resumed = restore(_toy(run, 300, log_every=7, checkpoint_every=70))
    expected = restore(_toy(reference, 300, log_every=7, checkpoint_every=70))
    assert resumed == expected == 300
    # the same parameters, and the same logged windows (the checkpoint held the open window)
    ref_state = load_checkpoint(checkpoints(reference / "checkpoints")[-1])
    state = load_checkpoint(checkpoints(run / "checkpoints")[-1])
    for key, value in ref_state["recipe"]["modules"]["actor"].items():
        assert torch.equal(value, state["recipe"]["modules"]["actor"][key]), key
    assert _csv_rows(run) == _csv_rows(reference)


def test_a_kill_before_the_first_checkpoint_leaves_no_logged_row_twice(tmp_path, reference):
    run = tmp_path / "run"
    proc = _train_until_logged(run, 3, signal.SIGKILL)  # rows of steps 7-21, no checkpoint yet
    if proc.returncode == 0:
        pytest.skip("the run finished before the kill")
    if checkpoints(run / "checkpoints"):  # a loaded machine let the run pass step 70 first
        pytest.skip("the run reached its first checkpoint before the kill landed")
    assert (run / "logs" / "scalars" / "loss_actor.csv").read_text().count("\n") >= 3
    subprocess.run([sys.executable, str(TOY), str(run), "300", "7", "70"], check=True)
    assert _csv_rows(run) == _csv_rows(reference)


def test_ranks_stop_when_the_torchrun_agent_is_killed(tmp_path):
    run = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        str(TOY), str(run), "1000000", "5", "500",
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    agent = subprocess.Popen(cmd, env=env, start_new_session=True, stderr=subprocess.DEVNULL)
    csv = run / "logs" / "scalars" / "loss_actor.csv"
    try:
        deadline = time.time() + 180
        while time.time() < deadline and not (csv.is_file() and csv.read_text().count("\n") > 2):
            assert agent.poll() is None, "torchrun ended early"
            time.sleep(0.2)
        ranks = [
            int(p) for p in os.listdir("/proc") if p.isdigit() and _parent_of(int(p)) == agent.pid
        ]
        assert len(ranks) == 2
        agent.send_signal(signal.SIGKILL)  # the agent alone: its ranks are in its session
        agent.wait()
        deadline = time.time() + 30
        while time.time() < deadline and any(_running(r) for r in ranks):
            time.sleep(0.2)
        assert not any(_running(r) for r in ranks), "the ranks trained on without their agent"
    finally:
        try:
            os.killpg(agent.pid, signal.SIGKILL)
        except ProcessLookupError:  # the whole session is gone
            pass
    # they stopped by checkpointing: a resume finds a readable checkpoint past the start
    assert restore(_toy(run, 1000000, log_every=5, checkpoint_every=500)) > 0


def _parent_of(pid):
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def _running(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


# ---------------------------------------------------------------------------- broken files
def test_a_truncated_newest_checkpoint_resumes_from_the_previous_one(tmp_path):
    ref = train(_toy(tmp_path / "ref", 80), progress=False)
    run = tmp_path / "run"
    train(_toy(run, 60, keep_checkpoints=3), progress=False)
    newest = checkpoints(run / "checkpoints")[-1]
    assert newest.name == "step_000000060.pt"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    with pytest.warns(UserWarning, match=r"step_000000060\.pt.*resuming from .*step_000000040"):
        resumed = train(_toy(run, 80, keep_checkpoints=3), progress=False)
    assert (run / "checkpoints" / "step_000000060.pt.corrupt").is_file()  # kept for a look
    for a, b in zip(_params(ref), _params(resumed), strict=True):
        assert torch.equal(a, b)
    assert _csv_rows(run) == _csv_rows(tmp_path / "ref")


def test_no_readable_checkpoint_is_a_clear_error(tmp_path):
    run = tmp_path / "run"
    train(_toy(run, 40), progress=False)
    for path in checkpoints(run / "checkpoints"):
        path.write_bytes(b"garbage")
    with pytest.raises(RunDirError, match="has no readable checkpoint"):
        train(_toy(run, 60), progress=False)


def test_a_reader_changes_nothing_in_a_broken_run(tmp_path):
    run = tmp_path / "run"
    train(_toy(run, 40), progress=False)
    newest = checkpoints(run / "checkpoints")[-1]
    newest.write_bytes(b"garbage")
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    with pytest.warns(UserWarning, match="skipped broken checkpoint"):
        assert restore(_toy(run, 40), write=False) == 20
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before


@pytest.mark.parametrize(
    "failure",
    [
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)),
        PermissionError(errno.EACCES, os.strerror(errno.EACCES)),
    ],
    ids=["disk-full", "permission"],
)
def test_a_failed_checkpoint_write_keeps_the_previous_one(tmp_path, monkeypatch, failure):
    run = tmp_path / "run"
    train(_toy(run, 20), progress=False)
    real_save = torch.save

    def failing_save(obj, f, *args, **kwargs):
        f.write(b"partial")  # some bytes reach the disk before the failure
        raise failure

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(CheckpointError) as err:
        train(_toy(run, 40), progress=False)
    monkeypatch.setattr(torch, "save", real_save)
    assert "step_000000040.pt" in str(err.value)
    assert errno.errorcode[failure.errno] in str(err.value)
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["step_000000020.pt"]  # no temporary file left, the former one intact
    assert restore(_toy(run, 40)) == 20


def test_a_non_finite_loss_stops_naming_the_step_and_the_last_checkpoint(tmp_path):
    run = tmp_path / "run"
    with pytest.raises(NonFiniteLossError) as err:
        train(_toy(run, 60, nan_at=33), progress=False)
    message = str(err.value)
    assert "loss_actor is nan at step 33" in message
    assert "step_000000020.pt" in message
    assert [p.name for p in checkpoints(run / "checkpoints")] == ["step_000000020.pt"]
    rows = (run / "logs" / "scalars" / "loss_actor.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [5, 10, 15, 20, 25, 30]  # no NaN logged


def test_non_finite_updates_can_be_skipped_and_are_counted(tmp_path):
    run = tmp_path / "run"
    recipe = train(_toy(run, 60, nan_at=33, nonfinite="skip"), progress=False)
    assert all(torch.isfinite(p).all() for p in recipe.actor.parameters())
    skipped = (run / "logs" / "scalars" / "nonfinite_skipped.csv").read_text().splitlines()
    assert skipped[-1] == "60,1.0" and skipped[5] == "30,0.0" and skipped[6] == "35,1.0"
    losses = (run / "logs" / "scalars" / "loss_actor.csv").read_text()
    assert "nan" not in losses  # the window's mean leaves the skipped update out


# ---------------------------------------------------------------------------- clear errors
@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_names_the_option():
    with pytest.raises(ConfigError, match=r"--device cuda: torch.cuda.is_available\(\) is False"):
        check_device("cuda")
    assert cli_main(["train", "gcbc", "--preset", "quick", "--device", "cuda"]) == 2


@pytest.mark.parametrize(
    "argv",
    [["-m", "torchrl_goalplan.cli", "collect", "--help"], ["-m", "torchrl_goalplan", "--help"]],
)
def test_entry_points_print_no_runpy_warning(argv):
    out = subprocess.run(
        [sys.executable, "-W", "error::RuntimeWarning", *argv], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "found in sys.modules" not in out.stderr


def test_the_collection_subprocess_uses_the_command_line_entry_point():
    import re

    root = Path(__file__).parents[2]
    folders = ("torchrl_goalplan", "examples", "benchmarks", "diagnostics", "tests")
    source = [p for f in folders for p in (root / f).rglob("*.py")]
    pattern = re.compile(r'"-m",\s*"torchrl_goalplan\.(data|recipes|envs)\.')
    spawned = [p for p in source if pattern.search(p.read_text())]
    assert spawned == []  # `-m torchrl_goalplan.data.X` would import X twice (runpy warns)


def test_a_metric_of_some_updates_only_is_logged_and_checked(tmp_path):
    """A metric returned every other update has its own count in the window."""

    class Sparse(ToyRecipe):
        def update(self, step):
            out = dict(super().update(step))
            if step % 2:
                out["sparse"] = torch.tensor(float("nan") if step == 13 else 1.0)
            return out

    with pytest.raises(NonFiniteLossError, match="sparse is nan at step 13"):
        train(Sparse(ToyConfig(run_dir=str(tmp_path / "run"), steps=20, log_every=10)))
