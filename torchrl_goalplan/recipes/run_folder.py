"""A run folder on disk: its config, its checkpoints and its logs.

What :func:`~torchrl_goalplan.recipes.engine.train` and the readers of a run
(:func:`~torchrl_goalplan.recipes.engine.restore`, ``torchrl-goalplan eval``) agree on:
``RUN/config.yaml`` names the recipe, ``RUN/checkpoints/step_*.pt`` hold
:data:`CHECKPOINT_FORMAT` payloads, ``RUN/logs`` holds the TorchRL logger's files.
"""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path
from typing import Any

import yaml

from torchrl_goalplan.recipes.config import ConfigError, RecipeConfig
from torchrl_goalplan.runs import LOCK_NAME
from torchrl_goalplan.training import (
    CheckpointError,
    atomic_write_text,
    checkpoints,
    load_checkpoint,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "RunDirError",
    "checkpoint_at",
    "last_kept_steps",
    "make_logger",
    "newest_readable",
    "prepare_run_dir",
    "read_checkpoint",
    "truncate_csv_logs",
]

#: Stored in every checkpoint; a file without it is not one of ours and is never loaded.
CHECKPOINT_FORMAT = "torchrl_goalplan.recipes checkpoint v1"


class RunDirError(RuntimeError):
    """The run folder belongs to something else (another recipe, or files that are not a run)."""


def make_logger(kind: str, run_dir: str | Path, exp_name: str = "logs") -> Any:
    """A TorchRL logger writing under ``run_dir``.

    Args:
        kind: ``"csv"`` (:class:`~torchrl.record.loggers.CSVLogger`), ``"tensorboard"`` or
            ``"wandb"`` (offline mode: nothing is sent anywhere).
        run_dir: the run folder.
        exp_name: the experiment's sub-folder name.

    Returns:
        The logger.

    Raises:
        ConfigError: for an unknown kind, or one whose package is not installed (the message
            says what to install).
    """
    from torchrl.record import loggers

    run_dir = Path(run_dir)
    if kind == "csv":
        return loggers.CSVLogger(exp_name=exp_name, log_dir=str(run_dir))
    needs = {"tensorboard": "tensorboard", "wandb": "wandb"}
    if kind not in needs:
        raise ConfigError(f"unknown logger {kind!r}; choose from ['csv', 'tensorboard', 'wandb']")
    if importlib.util.find_spec(needs[kind]) is None:
        raise ConfigError(f"logger {kind!r} needs `pip install {needs[kind]}`")
    if kind == "tensorboard":
        return loggers.TensorboardLogger(exp_name=exp_name, log_dir=str(run_dir))
    return loggers.WandbLogger(exp_name=exp_name, offline=True, save_dir=str(run_dir))


def prepare_run_dir(name: str, cfg: RecipeConfig, run_dir: Path, write: bool = True) -> None:
    """Check the run folder is new or one of recipe ``name``; with ``write``, write its config.

    Args:
        name: the recipe's name (``config.yaml``'s ``recipe``).
        cfg: its config (written to ``config.yaml``).
        run_dir: the run folder.
        write: write ``config.yaml`` (``False`` for readers).

    Raises:
        RunDirError: if the folder holds files but no run, or a run of another recipe.
    """
    config_path = run_dir / "config.yaml"
    if (
        not checkpoints(run_dir / "checkpoints")
        and run_dir.exists()
        and any(p.name != LOCK_NAME for p in run_dir.iterdir())
        and not config_path.exists()
    ):
        raise RunDirError(f"{run_dir} holds files but no run of a recipe; choose another run_dir")
    if config_path.exists():
        saved = yaml.safe_load(config_path.read_text()) or {}
        if saved.get("recipe") != name:
            raise RunDirError(f"{run_dir} is a run of recipe {saved.get('recipe')!r}, not {name!r}")
    if write:
        run_dir.mkdir(parents=True, exist_ok=True)
        text = f"recipe: {name}\n" + cfg.to_yaml()
        atomic_write_text(text, config_path)


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint's payload; CheckpointError if unreadable, RunDirError if not ours."""
    state = load_checkpoint(path)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise RunDirError(f"{path} is not a checkpoint of torchrl_goalplan.recipes")
    return state


def newest_readable(run_dir: Path, write: bool) -> tuple[Path | None, dict[str, Any] | None]:
    """The newest checkpoint that loads, and its payload; broken newer ones are set aside.

    A truncated or corrupt file is skipped with a warning naming it and the one used instead;
    when ``write``, it is renamed ``*.pt.corrupt`` (kept for a look, and never taken again for
    a checkpoint nor overwritten by the resumed run's own write of that step).
    """
    broken: list[str] = []
    for path in reversed(checkpoints(run_dir / "checkpoints")):
        try:
            state = read_checkpoint(path)
        except CheckpointError as err:
            broken.append(str(err))
            if write:
                path.rename(path.with_name(path.name + ".corrupt"))
            continue
        if broken:
            aside = " (renamed *.pt.corrupt)" if write else ""
            warnings.warn(
                f"{run_dir}: skipped broken checkpoint(s){aside}: {'; '.join(broken)}; "
                f"resuming from {path}",
                stacklevel=3,
            )
        return path, state
    if broken:
        raise RunDirError(f"{run_dir} has no readable checkpoint: {'; '.join(broken)}")
    return None, None


def checkpoint_at(run_dir: Path, step: int) -> Path:
    """The kept checkpoint of ``step``; RunDirError naming the kept steps if there is none."""
    path = run_dir / "checkpoints" / f"step_{step:09d}.pt"
    if not path.is_file():
        kept = sorted(int(p.stem.split("_")[1]) for p in checkpoints(run_dir / "checkpoints"))
        raise RunDirError(
            f"{run_dir} has no checkpoint of step {step}; kept steps: {kept or 'none'} "
            "(keep_checkpoints sets how many are kept)"
        )
    return path


def last_kept_steps(run_dir: Path, k: int) -> list[int]:
    """The steps of the ``k`` newest kept checkpoints of ``run_dir``, oldest first.

    Args:
        run_dir: a run folder.
        k: how many (>= 1).

    Returns:
        ``k`` steps, increasing.

    Raises:
        ValueError: if ``k < 1``.
        RunDirError: if fewer than ``k`` checkpoints are kept, naming them and
            ``keep_checkpoints``.
    """
    if k < 1:
        raise ValueError(f"--last must be >= 1, got {k}")
    kept = sorted(int(p.stem.split("_")[1]) for p in checkpoints(run_dir / "checkpoints"))
    if len(kept) < k:
        raise RunDirError(
            f"{run_dir} keeps {len(kept)} checkpoint(s) (steps {kept or 'none'}), fewer than the "
            f"{k} asked for: train with keep_checkpoints >= {k} (the run's checkpoint_every "
            "sets their spacing)"
        )
    return kept[-k:]


def truncate_csv_logs(run_dir: Path, step: int) -> None:
    """Drop the CSV logger's rows after ``step``: the resumed run logs those steps again."""
    for path in (run_dir / "logs" / "scalars").glob("*.csv"):
        lines = path.read_text().splitlines(keepends=True)
        kept = [ln for ln in lines if ln.strip() and int(float(ln.split(",", 1)[0])) <= step]
        if len(kept) != len(lines):
            atomic_write_text("".join(kept), path)
