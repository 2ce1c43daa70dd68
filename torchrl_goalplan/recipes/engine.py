"""The training engine shared by every recipe: run folders, seeding, the loop, checkpoints, logs.

A recipe (one algorithm's training, see :class:`Recipe`) says what to build and what one update
is; :func:`train` does the rest, the same way for all of them:

* the run folder holds ``config.yaml``, ``checkpoints/step_*.pt`` and the logger's files; a
  folder that holds files but no run of the same recipe is never written into;
* seeding, then ``build()``, then, if a checkpoint exists, its parameters, optimiser states and
  every RNG state: a resumed run continues bit for bit where the checkpoint was taken, also
  after ``kill -9`` (checkpoints are written atomically);
* the loop keeps each update's metrics as tensors and moves them to the host once every
  ``log_every`` steps (one sync), logs their means through a TorchRL logger (CSV by default,
  TensorBoard or W&B offline), and shows a progress bar that stays readable in a log file;
* ``autocast="bf16"`` runs every update under :func:`torch.autocast` with bfloat16: the
  networks' matmuls run in bfloat16, parameters, gradients and optimiser states stay float32,
  and no loss scaling is needed. The whole update is wrapped, its backward pass included (the
  engine cannot tell a recipe's forward from its backward); autograd runs each backward op in
  its forward op's dtype either way;
* under ``torchrun`` with several processes, the same loop trains data-parallel
  (:mod:`torchrl_goalplan.distributed`): ``batch_size`` stays the global batch, gradients are
  averaged over the ranks, rank 0 alone writes the run folder, the logs and the checkpoints,
  and a checkpoint resumes on any number of processes.

Examples:
    >>> import tempfile, torch
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class LineConfig(TrainConfig):
    ...     lr: float = 0.1
    ...     "Learning rate."
    >>> class FitLine(Recipe):
    ...     name = "line"
    ...     config_cls = LineConfig
    ...     def build(self):
    ...         self.w = torch.nn.Linear(1, 1)
    ...         self.modules = {"w": self.w}
    ...         self.optimizers = {"w": torch.optim.SGD(self.w.parameters(), lr=self.cfg.lr)}
    ...     def update(self, step):
    ...         x = torch.randn(32, 1)
    ...         loss = (self.w(x) - 3 * x).pow(2).mean()
    ...         self.optimizers["w"].zero_grad(); loss.backward(); self.optimizers["w"].step()
    ...         return {"loss": loss.detach()}
    >>> cfg = LineConfig(run_dir=tempfile.mkdtemp() + "/run", steps=200, log_every=50)
    >>> recipe = train(FitLine(cfg), progress=False)
    >>> round(recipe.w.weight.item(), 2)
    3.0
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import torch
import torch.distributed as dist

from torchrl_goalplan.distributed import (
    BatchSharder,
    GradientAverager,
    ProcessInfo,
    average_buffers,
    broadcast_modules,
    init_process_group,
    launched_by_torchrun,
)
from torchrl_goalplan.modules.input_norm import upgrade_legacy_keys
from torchrl_goalplan.recipes.config import ConfigError, RecipeConfig
from torchrl_goalplan.recipes.evaluation import (
    EvalSettings,
    evaluate_recipe,
    markdown_table,
    run_test_goals,
    success_row,
)
from torchrl_goalplan.recipes.run_folder import (
    CHECKPOINT_FORMAT,
    RunDirError,
    checkpoint_at,
    make_logger,
    newest_readable,
    prepare_run_dir,
    read_checkpoint,
    truncate_csv_logs,
)
from torchrl_goalplan.runs import (
    Preempted,
    RunInUseError,
    RunLock,
    StopRequest,
    watch_parent,
)
from torchrl_goalplan.training import (
    CheckpointError,
    latest_checkpoint,
    progress_bar,
    rng_state,
    save_checkpoint,
    seed_everything,
    set_rng_state,
)

__all__ = [
    "NonFiniteLossError",
    "Recipe",
    "TrainConfig",
    "restore",
    "train",
]

T = TypeVar("T")


class NonFiniteLossError(RuntimeError):
    """An update's metric was NaN or infinite; training stopped before the next checkpoint."""


@dataclass
class TrainConfig(RecipeConfig):
    """The fields every recipe shares: where, how long, how often to log and checkpoint."""

    run_dir: str = ""
    "Folder of the run: config.yaml, checkpoints/, logs, results ('' -> outputs/<recipe>)."
    seed: int = 0
    "Seed of torch, NumPy and Python's random (and of data collection, if a recipe collects)."
    device: str = "cpu"
    "Device of the networks and of the sampled batches."
    num_threads: int = 1
    "torch intra-op threads (1 suits small networks on a shared 2-core CPU)."
    steps: int = 1000
    "Training steps (a recipe says what one step updates)."
    log_every: int = 100
    "Steps between logger writes; each write holds the mean over those steps."
    checkpoint_every: int = 1000
    "Steps between checkpoints (and one at the end); a multiple of log_every."
    keep_checkpoints: int = 2
    "Newest checkpoints kept on disk."
    logger: Literal["csv", "tensorboard", "wandb"] = "csv"
    "TorchRL logger: csv (no extra package), tensorboard, or wandb in offline mode."
    env_workers: bool = False
    "Step collection and evaluation envs in worker processes (ParallelEnv; not TAP's)."
    autocast: Literal["none", "bf16"] = "none"
    "Run each update under bfloat16 autocast (for CUDA; slow on CPUs without native bf16)."
    deterministic: bool = False
    "Deterministic kernels (torch.use_deterministic_algorithms): slower; ops without one raise."
    nonfinite: Literal["raise", "skip"] = "raise"
    "A NaN/inf metric: raise (stop, naming the step) or skip optimiser steps with such gradients."

    def validate(self) -> None:
        """Check the schedule fields and that the device exists on this machine.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        check_device(self.device)
        self.check_at_least(1, "log_every", "checkpoint_every", "keep_checkpoints", "num_threads")
        if self.steps < 0:
            raise ConfigError(f"steps must be >= 0, got {self.steps}")
        if self.checkpoint_every % self.log_every:
            raise ConfigError(
                f"checkpoint_every ({self.checkpoint_every}) must be a multiple of log_every "
                f"({self.log_every}): a resumed run must log the same windows"
            )


def check_device(device: str) -> None:
    """Refuse a ``device`` this machine does not have, naming the option.

    Args:
        device: a torch device string (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``).

    Raises:
        ConfigError: for a malformed device, or CUDA / MPS where torch has none.

    Example:
        >>> check_device("cpu")
        >>> try:
        ...     check_device("gpu")
        ... except ConfigError as err:
        ...     print(err)
        device 'gpu' is not a torch device (e.g. cpu, cuda, cuda:1, mps)
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(
            f"device {device!r} is not a torch device (e.g. cpu, cuda, cuda:1, mps)"
        ) from err
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            built = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "CPU-only"
            raise ConfigError(
                f"--device {device}: torch.cuda.is_available() is False on this machine "
                f"(torch {torch.__version__}, {built}); use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(
                f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device}: torch.backends.mps.is_available() is False")


class Recipe:
    """One algorithm's training, driven by :func:`train`.

    Subclasses set ``name`` and ``config_cls`` and implement :meth:`build` (data, networks,
    losses, optimisers; fill :attr:`modules` and :attr:`optimizers`, whose states the
    checkpoints hold) and :meth:`update` (one training step; return the step's metrics as
    detached tensors, never Python floats, so that nothing waits on the device). A recipe with
    more state than modules and optimisers (e.g. a schedule) extends :meth:`state_dict` and
    :meth:`load_state_dict`.

    A recipe that evaluates follows the evaluation contract
    (:mod:`torchrl_goalplan.recipes.evaluation`): it lists its :attr:`methods`, says how its
    episodes run (:meth:`eval_settings`) and builds one policy per method
    (:meth:`make_policy`); the engine's runner does the rest (:meth:`evaluate`): the run's
    :meth:`test_goals`, the networks of :meth:`eval_modules` in eval mode, one row per method
    (:meth:`result_row`). A recipe evaluated otherwise (returns on a reward task) overrides
    :meth:`evaluate` itself.

    Args:
        cfg: the recipe's config (an instance of ``config_cls``).
    """

    name: ClassVar[str] = ""
    config_cls: ClassVar[type[TrainConfig]] = TrainConfig

    def __init__(self, cfg: TrainConfig) -> None:
        if not isinstance(cfg, self.config_cls):
            raise TypeError(f"{type(self).__name__} needs a {self.config_cls.__name__}")
        self.cfg = cfg
        self.modules: dict[str, torch.nn.Module] = {}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.step = 0
        self.world = ProcessInfo()
        self.sharder = BatchSharder(self.world)
        self._engine_state: dict[str, Any] = {}  # the loop's own state from a checkpoint

    @property
    def run_dir(self) -> Path:
        """The run folder (``outputs/<name>`` when the config leaves it empty)."""
        return Path(self.cfg.run_dir or f"outputs/{self.name}")

    @property
    def dataset_path(self) -> Path:
        """Where the run's dataset is; readers such as ``eval --waypoints`` load it from there.

        The default: the config's ``dataset_root``, else ``RUN/dataset``.
        """
        root = getattr(self.cfg, "dataset_root", "")
        return Path(root) if root else self.run_dir / "dataset"

    def build(self) -> None:
        """Build data, networks, losses and optimisers (called once, after seeding)."""
        raise NotImplementedError

    def update(self, step: int) -> Mapping[str, torch.Tensor]:
        """One training step; returns its metrics as detached tensors.

        Args:
            step: the 0-based index of this step.
        """
        raise NotImplementedError

    def draw(self, sample: Callable[[], T]) -> T:
        """A training batch: ``sample()`` in one process, this rank's share of it under torchrun.

        Recipes draw every training batch through this method, so that data-parallel runs
        see the one-process run's global batches
        (:class:`~torchrl_goalplan.distributed.BatchSharder`).

        Args:
            sample: draws one global batch (batch dimension first).
        """
        return self.sharder.draw(sample)

    # ------------------------------------------------------------ the evaluation contract
    @property
    def methods(self) -> tuple[str, ...]:
        """The evaluated methods: the config's ``methods`` field (none without one)."""
        return tuple(getattr(self.cfg, "methods", ()))

    def test_goals(self) -> Any:
        """The run's fixed test goals.

        Returns:
            By default the task's own (:func:`~.evaluation.run_test_goals` of the config's
            ``task``, ``num_goals`` and ``goal_seed``).
        """
        cfg: Any = self.cfg
        return run_test_goals(self.run_dir, cfg.task, cfg.num_goals, cfg.goal_seed)

    def eval_settings(self) -> EvalSettings:
        """How the test episodes run (steps, envs, seed, success definition)."""
        raise NotImplementedError(f"{type(self).__name__} does not say how it evaluates")

    def make_policy(self, method: str, env: Any) -> Any:
        """The TensorDict policy of one method for the batched test ``env``.

        Args:
            method: one of :attr:`methods`.
            env: the batched env the policy will act in (its specs size planners).

        Returns:
            The policy (reads the env's keys, writes ``"action"``).
        """
        raise NotImplementedError(f"{type(self).__name__} has no evaluated methods")

    def eval_modules(self) -> list[torch.nn.Module]:
        """The networks put in eval mode while evaluating (default: :attr:`modules`)."""
        return list(self.modules.values())

    def result_row(self, method: str, result: Mapping[str, Any]) -> dict[str, Any]:
        """One method's result row (default :func:`~.evaluation.success_row`)."""
        return success_row(method, result)

    def evaluate(self) -> list[dict[str, Any]] | None:
        """Every method of :attr:`methods` on the run's test goals (``None``: no methods).

        Returns:
            One row per method (:meth:`result_row`), or ``None``.
        """
        if not self.methods:
            return None
        return evaluate_recipe(self)

    def results_table(self, rows: Sequence[Mapping[str, Any]]) -> str:
        """:meth:`evaluate`'s rows as a markdown table (success rates by default)."""
        return markdown_table(rows)

    def state_dict(self) -> dict[str, Any]:
        """Modules' and optimisers' states (what a checkpoint holds besides the RNGs)."""
        return {
            "modules": {k: m.state_dict() for k, m in self.modules.items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output.

        Raises:
            RunDirError: if the checkpoint holds other modules or optimisers than this recipe.
        """
        for part, own in (("modules", self.modules), ("optimizers", self.optimizers)):
            saved = state[part]
            if set(saved) != set(own):
                raise RunDirError(
                    f"the checkpoint's {part} are {sorted(saved)}, this recipe has {sorted(own)}"
                )
            for key, obj in own.items():
                if isinstance(obj, torch.nn.Module):  # runs saved before Standardize was shared
                    upgrade_legacy_keys(saved[key], obj.state_dict().keys())
                obj.load_state_dict(saved[key])


def _pin_shared_dataset(recipe: Recipe) -> None:
    """Write a dataset folder outside the run folder into the config as an absolute path.

    A default dataset folder relative to the working directory (tap's ``outputs/tap_*``) would
    send a later ``eval RUN`` started elsewhere to collect the data again; one inside the run
    folder moves with it and stays as it is.
    """
    cfg: Any = recipe.cfg
    if "dataset_root" not in {f.name for f in dataclasses.fields(cfg)} or cfg.dataset_root:
        return
    path, run_dir = recipe.dataset_path.resolve(), recipe.run_dir.resolve()
    if not path.is_relative_to(run_dir):
        recipe.cfg = dataclasses.replace(cfg, dataset_root=str(path))


def restore(recipe: Recipe, step: int | None = None, *, write: bool = True) -> int:
    """Seed and build ``recipe`` in its run folder, and load its newest checkpoint if any.

    The newest checkpoint that loads is used: a truncated or corrupt newer one is skipped with
    a warning naming both files (and, when ``write``, renamed ``*.pt.corrupt``).

    Args:
        recipe: the recipe, holding its config.
        step: load the kept checkpoint of this step instead of the newest (e.g. to evaluate a
            learning curve from ``keep_checkpoints`` checkpoints).
        write: write the run's ``config.yaml`` and set broken checkpoints aside (training);
            ``False`` for readers, which change nothing in the folder.

    Returns:
        The step the recipe is at (0 without a checkpoint); also stored as ``recipe.step``.

    Raises:
        RunDirError: if the run folder belongs to something else, a checkpoint is not ours,
            ``step`` has no kept checkpoint, or no checkpoint of the folder is readable.
    """
    if write:
        _pin_shared_dataset(recipe)
    cfg = recipe.cfg
    info = init_process_group(cfg.device)
    recipe.world, recipe.sharder = info, BatchSharder(info)
    ckpt: Path | None = None
    state: dict[str, Any] | None = None
    if info.is_main:
        prepare_run_dir(recipe.name, recipe.cfg, recipe.run_dir, write)
        if step is not None:
            ckpt = checkpoint_at(recipe.run_dir, step)
            try:
                state = read_checkpoint(ckpt)
            except CheckpointError as err:
                raise RunDirError(str(err)) from err
        else:
            ckpt, state = newest_readable(recipe.run_dir, write)
    if info.distributed:  # rank 0 has checked the folder and chosen the checkpoint
        chosen = [None if ckpt is None else str(ckpt)]
        dist.broadcast_object_list(chosen, src=0)
        if not info.is_main and chosen[0] is not None:
            ckpt = Path(chosen[0])
            state = read_checkpoint(ckpt)
    torch.set_num_threads(cfg.num_threads)
    if cfg.deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.benchmark = False
    seed_everything(cfg.seed)
    if info.distributed:  # rank 0 builds first: it alone collects a missing dataset
        if info.is_main:
            recipe.build()
        dist.barrier()
        if not info.is_main:
            recipe.build()
        broadcast_modules(recipe.modules)  # one set of initial weights, as DDP starts
        shared = [rng_state()]
        dist.broadcast_object_list(shared, src=0)
        set_rng_state(shared[0])
        GradientAverager(recipe.optimizers)
    else:
        recipe.build()
    recipe.step = 0
    rank_states = None
    recipe._engine_state = {}
    if state is not None:
        recipe.load_state_dict(state["recipe"])
        set_rng_state(state["rng"])
        rank_states = state.get("rank_rng")
        recipe.step = int(state["step"])
        recipe._engine_state = state.get("engine") or {}
    recipe.sharder.split_streams(cfg.seed, recipe.step, rank_states)
    return recipe.step


class _NonFiniteSkipper:
    """Skips every optimiser step whose gradients hold a NaN or inf (``nonfinite="skip"``).

    A step pre-hook on each optimiser (registered after the ranks' gradient averaging, so
    that every rank decides alike) drops the gradients of such a step, which optimisers then
    leave alone. Deciding needs the gradients' finiteness on the host: one sync per optimiser
    step, paid only by runs that ask for skipping.
    """

    def __init__(self, optimizers: Mapping[str, torch.optim.Optimizer], skipped: int) -> None:
        self.skipped = skipped
        self._handles = [opt.register_step_pre_hook(self._hook) for opt in optimizers.values()]

    def _hook(self, optimizer: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
        params = [p for group in optimizer.param_groups for p in group["params"]]
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        finite = torch.stack([torch.isfinite(g).all() for g in grads]).all()
        if not bool(finite):
            for p in params:
                p.grad = None
            self.skipped += 1

    def remove(self) -> None:
        """Remove the hooks."""
        for handle in self._handles:
            handle.remove()


def _window_means(
    window: Mapping[str, list[torch.Tensor]], skip: bool
) -> tuple[list[str], list[torch.Tensor], torch.Tensor]:
    """The names, the values (one tensor per metric) and the means ``(K,)`` of a log window.

    A metric may be returned by only some updates, so each has its own count. With ``skip``,
    the mean leaves out non-finite values (the skipped updates).
    """
    names = list(window)
    values = [torch.stack(window[k]).float() for k in names]
    if skip:
        means = torch.stack(
            [torch.where(v.isfinite(), v, 0.0).sum() / v.isfinite().sum() for v in values]
        )
    else:
        means = torch.stack([v.mean() for v in values])
    return names, values, means


def _agree_to_stop(stop: StopRequest, world: ProcessInfo, device: torch.device) -> int:
    """The signal every rank stops for (0: go on); one small all_reduce under torchrun."""
    signum = stop.signum or 0
    if world.distributed:
        flag = torch.tensor([signum], dtype=torch.int64, device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        signum = int(flag.item())
    return signum


#: Set once per process: a torchrun rank stops when its agent dies.
_PARENT_WATCH: list[Any] = []
_PARENT_DIED: list[bool] = []


def _watch_torchrun_agent() -> None:
    """Under torchrun, SIGTERM this rank when the agent dies (once per process)."""
    if _PARENT_WATCH or not (launched_by_torchrun() or "TORCHELASTIC_RUN_ID" in os.environ):
        return

    def on_death() -> None:
        _PARENT_DIED.append(True)
        os.kill(os.getpid(), signal.SIGTERM)

    _PARENT_WATCH.append(watch_parent(on_death))


def _lock_run(recipe: Recipe, info: ProcessInfo) -> RunLock | None:
    """Rank 0 takes the run folder's lock; under torchrun every rank learns the outcome."""
    lock, error = None, None
    if info.is_main:
        try:
            lock = RunLock(recipe.run_dir).acquire()
        except RunInUseError as err:
            error = str(err)
    if info.distributed:
        shared = [error]
        dist.broadcast_object_list(shared, src=0)
        error = shared[0]
    if error is not None:
        raise RunInUseError(error)
    return lock


def train(recipe: Recipe, *, progress: bool = True, stop_after: int | None = None) -> Recipe:
    """Build ``recipe``, resume it from its newest checkpoint if any, and train it.

    While it trains, the run folder is locked (:class:`~torchrl_goalplan.runs.RunLock`, rank 0
    holds it under torchrun), and SIGTERM / SIGINT finish the current update, write a
    checkpoint and raise :class:`~torchrl_goalplan.runs.Preempted` (every rank at the same
    step); under torchrun a rank whose agent died stops the same way. A metric that turns NaN
    or infinite raises :class:`NonFiniteLossError` (``nonfinite="raise"``) before any
    checkpoint holds it, or its update is skipped and counted (``"skip"``).

    Args:
        recipe: the recipe, holding its config.
        progress: show a progress bar.
        stop_after: stop after this many steps of this call, rounded up to a multiple of
            ``log_every`` (a checkpoint is written there), e.g. to split a long run across
            sessions; ``None`` runs to ``cfg.steps``.

    Returns:
        The trained recipe.

    Raises:
        RunDirError: if the run folder belongs to something else, or a checkpoint is not ours.
        RunInUseError: if another live process holds the run folder.
        Preempted: after a stop on a signal (the checkpoint is written).
        NonFiniteLossError: naming the step, the metric and the last checkpoint.
        CheckpointError: if a checkpoint cannot be written (the former ones stay intact).
    """
    info = init_process_group(recipe.cfg.device)
    _watch_torchrun_agent()
    lock = _lock_run(recipe, info)
    try:
        return _train(recipe, progress, stop_after)
    finally:
        if lock is not None:
            lock.release()


class _LogWindow:
    """The log window's metrics (one detached value per update) and their steps.

    A checkpoint taken inside a window (a stop on a signal) holds it in its engine state.
    """

    def __init__(self, saved: Mapping[str, Any], skip: bool) -> None:
        self.values: dict[str, list[torch.Tensor]] = {
            k: list(v.unbind(0)) for k, v in (saved.get("log_window") or {}).items()
        }
        self.steps: dict[str, list[int]] = dict(saved.get("log_window_steps") or {})
        self.skip = skip

    def add(self, metrics: Mapping[str, torch.Tensor], step: int) -> None:
        """Append the metrics of update ``step`` (detached, left on their device)."""
        for key, value in metrics.items():
            self.values.setdefault(key, []).append(value.detach())
            self.steps.setdefault(key, []).append(step)

    def state(self) -> dict[str, Any]:
        """The window as checkpointed in the engine state."""
        return {
            "log_window": {k: torch.stack(v) for k, v in self.values.items()},
            "log_window_steps": self.steps,
        }

    def refuse_nonfinite(self, names: list[str], values: list[torch.Tensor], run_dir: Path) -> None:
        """Raise :class:`NonFiniteLossError` for the earliest non-finite value (unless skipping)."""
        if self.skip:
            return
        found = []  # (step, metric, value) of each metric's first non-finite value
        for name, v in zip(names, values, strict=True):
            bad = (~v.isfinite()).nonzero()
            if len(bad):
                i = int(bad[0])
                found.append((self.steps[name][i], name, v[i].item()))
        if not found:
            return
        first, name, value = min(found)  # 0-based steps, as Recipe.update(step) counts
        last = latest_checkpoint(run_dir / "checkpoints")
        raise NonFiniteLossError(
            f"{run_dir}: {name} is {value} at step {first}; training "
            f"stopped, the last checkpoint ({last or 'none: none was written yet'}) was written "
            "before it. Set nonfinite='skip' to skip updates with non-finite gradients instead"
        )


def _checkpoint(
    recipe: Recipe, step: int, window: _LogWindow, skipper: _NonFiniteSkipper | None
) -> Path | None:
    """Write the checkpoint of ``step`` (rank 0) once every rank is there; its path or ``None``."""
    world = recipe.world
    rank_states = None
    if world.distributed:
        average_buffers(recipe.modules)
        rank_states = [None] * world.world_size
        dist.all_gather_object(rank_states, rng_state())
    path = None
    if world.is_main:
        engine_state: dict[str, Any] = window.state()
        if skipper is not None:
            engine_state["nonfinite_skipped"] = skipper.skipped
        payload = {
            "format": CHECKPOINT_FORMAT,
            "recipe_name": recipe.name,
            "step": step,
            "config": recipe.cfg.to_dict(),
            "recipe": recipe.state_dict(),
            "rng": recipe.sharder.state(),
            "rank_rng": rank_states,
            "world_size": world.world_size,
            "engine": engine_state,
        }
        path = save_checkpoint(
            recipe.run_dir / "checkpoints", step, payload, recipe.cfg.keep_checkpoints
        )
    if world.distributed:
        dist.barrier()  # no rank runs ahead of a checkpoint being written
    return path


def _log_window(
    recipe: Recipe,
    window: _LogWindow,
    logger: Any,
    skipper: _NonFiniteSkipper | None,
    comm_device: torch.device,
    done: int,
    since: tuple[float, int],
) -> float:
    """Log the ranks' mean of the window after ``done`` updates and clear it; return the time.

    ``since``: ``(time, updates done)`` of the previous log. ``logger``: ``None`` off rank 0.
    """
    names, values, means = _window_means(window.values, window.skip)
    if recipe.world.distributed:  # the ranks' mean
        means = means.to(comm_device)
        dist.all_reduce(means)
        means = means / recipe.world.world_size
    host = means.tolist()  # the one host sync of a window
    if not all(math.isfinite(v) for v in host):
        window.refuse_nonfinite(names, values, recipe.run_dir)
    now = time.perf_counter()
    if logger is not None:
        t0, last = since
        for key, value in zip(names, host, strict=True):
            logger.log_scalar(key, value, step=done)
        logger.log_scalar("updates_per_second", (done - last) / (now - t0), done)
        if skipper is not None:
            logger.log_scalar("nonfinite_skipped", skipper.skipped, step=done)
    window.values.clear()
    window.steps.clear()
    return now


def _train(recipe: Recipe, progress: bool, stop_after: int | None) -> Recipe:
    """:func:`train` once the process group is up and the run folder locked."""
    cfg = recipe.cfg
    start = restore(recipe)
    end = cfg.steps
    if stop_after is not None:  # stop on a log boundary, so a resumed run logs the same windows
        end = min(cfg.steps, -(-(start + stop_after) // cfg.log_every) * cfg.log_every)
    if start >= end:
        return recipe
    world = recipe.world
    if world.is_main and cfg.logger == "csv":  # also at 0: a run killed before its first checkpoint
        truncate_csv_logs(recipe.run_dir, start)
    logger = make_logger(cfg.logger, recipe.run_dir) if world.is_main else None
    # gloo reduces host tensors, nccl device ones
    comm_device = (
        torch.device(cfg.device)
        if dist.is_initialized() and (dist.get_backend() == "nccl")
        else torch.device("cpu")
    )
    skip = cfg.nonfinite == "skip"
    saved = recipe._engine_state
    skipper = (
        _NonFiniteSkipper(recipe.optimizers, int(saved.get("nonfinite_skipped", 0)))
        if skip
        else None
    )
    window = _LogWindow(saved, skip)
    bar = progress_bar(
        range(start, end),
        desc=recipe.name,
        initial=start,
        total=cfg.steps,
        disable=not (progress and world.is_main),
    )
    t0, last = time.perf_counter(), start
    amp = (
        torch.autocast(torch.device(cfg.device).type, dtype=torch.bfloat16)
        if cfg.autocast == "bf16"
        else contextlib.nullcontext()
    )
    try:
        with StopRequest() as stop:
            for step in bar:
                with amp:
                    metrics = recipe.update(step)
                window.add(metrics, step)
                done = step + 1
                if done % cfg.log_every == 0 or done == end:
                    t0 = _log_window(recipe, window, logger, skipper, comm_device, done, (t0, last))
                    last = done
                signum = _agree_to_stop(stop, world, comm_device)
                if signum and window.values:  # a stop inside a window: its values are checkpointed
                    names, values, _ = _window_means(window.values, skip)
                    window.refuse_nonfinite(names, values, recipe.run_dir)
                path = None
                if done % cfg.checkpoint_every == 0 or done == end or signum:
                    path = _checkpoint(recipe, done, window, skipper)
                recipe.step = done
                if signum:
                    why = _SIGNAL_NAMES.get(signum, f"signal {signum}")
                    if _PARENT_DIED:
                        why += " (the torchrun agent died)"
                    raise Preempted(signum, done, path, why)
    finally:
        bar.close()
        if skipper is not None:
            skipper.remove()
    return recipe


_SIGNAL_NAMES = {int(signal.SIGTERM): "SIGTERM", int(signal.SIGINT): "SIGINT"}
