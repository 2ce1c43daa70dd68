"""Collect an offline dataset: run a behaviour policy in TorchRL envs, write LeRobot v3.0.

Library entry point :func:`collect_dataset`; command line ``torchrl-goalplan collect`` (or
``torchrl-goalplan-collect``, ``python -m torchrl_goalplan.cli collect``), see :func:`main`.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

from torchrl_goalplan.data.collection.policies import POLICY_NAMES, make_policy
from torchrl_goalplan.data.lerobot.schema import DEFAULT_KEY_MAP, normalize_key_map
from torchrl_goalplan.data.lerobot.writer import LeRobotWriter
from torchrl_goalplan.envs import make_env
from torchrl_goalplan.training import progress_bar

__all__ = ["CollectionResult", "collect_dataset", "main"]


@dataclass
class CollectionResult:
    """What :func:`collect_dataset` did.

    Attributes:
        root: dataset folder.
        repo_id: LeRobot repo id written in the metadata.
        num_episodes: episodes saved (fewer than asked for if interrupted).
        num_frames: frames (transitions) saved.
        env_steps: env steps taken, unfinished episodes included.
        seconds: wall time of the collection loop after the first reset, episode writing and
            ``finalize`` included.
        setup_seconds: wall time before the loop (building the policy and the writer, the env's
            first reset; ParallelEnv workers start here).
        interrupted: whether an exception stopped the collection (it was re-raised).
        episodes: the saved episodes as TensorDicts ``[T]`` when ``keep_episodes=True``.
    """

    root: Path
    repo_id: str
    num_episodes: int
    num_frames: int
    env_steps: int
    seconds: float
    setup_seconds: float = 0.0
    interrupted: bool = False
    episodes: list[TensorDictBase] = field(default_factory=list, repr=False)

    @property
    def steps_per_second(self) -> float:
        """Env steps per second, writing included."""
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> str:
        """One line describing the result."""
        state = "INTERRUPTED, " if self.interrupted else ""
        return (
            f"{state}wrote {self.num_episodes} episodes / {self.num_frames} frames to "
            f"{self.root} (repo_id {self.repo_id}) in {self.seconds:.1f} s "
            f"({self.steps_per_second:.0f} env steps/s; setup {self.setup_seconds:.1f} s)"
        )


def _infer_fps(env: EnvBase) -> int | None:
    """Frames per second from the underlying gymnasium env (``1 / dt`` or ``render_fps``)."""
    for _ in range(8):  # unwrap TorchRL transforms / batched envs
        if isinstance(env, TransformedEnv):
            env = env.base_env
        elif isinstance(env, SerialEnv) and vars(env).get("_envs"):
            env = vars(env)["_envs"][0]
        else:
            break
    gym_env = vars(env).get("_env")
    if gym_env is None:
        return None
    if isinstance(getattr(gym_env, "envs", None), (list, tuple)):  # a gymnasium vector env
        gym_env = gym_env.envs[0]
    unwrapped = getattr(gym_env, "unwrapped", gym_env)
    dt = getattr(unwrapped, "dt", None)
    if isinstance(dt, (int, float)) and dt > 0:
        return max(1, round(1.0 / dt))
    fps = (getattr(gym_env, "metadata", None) or {}).get("render_fps")
    return int(fps) if fps else None


def _env_factory(
    name: str, *, from_pixels: bool, image_size: int, episode_steps: int | None, env_kwargs: dict
) -> Callable[[int | None], EnvBase]:
    def factory(seed: int | None, num_envs: int | None = None) -> EnvBase:
        return make_env(
            name,
            from_pixels=from_pixels,
            image_size=image_size,
            seed=seed,
            max_episode_steps=episode_steps,
            num_envs=num_envs,
            **env_kwargs,
        )

    return factory


def _build_env(
    env: str | EnvBase | Callable[[], EnvBase],
    *,
    num_envs: int,
    parallel: bool,
    seed: int | None,
    from_pixels: bool,
    image_size: int,
    episode_steps: int | None,
    env_kwargs: dict,
) -> tuple[EnvBase, str, bool, Callable[[], EnvBase] | None]:
    """Return ``(env, env_name, owned, probe)``; ``owned`` envs are closed by the collector.

    ``probe`` builds one more single env (to read its fps) when ``env`` is batched.
    """
    probe = None
    if isinstance(env, EnvBase):
        if num_envs != 1:
            raise ValueError("num_envs applies to env names or factories, not to env instances.")
        name = type(env).__name__
        out, owned = env, False
    else:
        if isinstance(env, str):
            name = env
            factory = _env_factory(
                env,
                from_pixels=from_pixels,
                image_size=image_size,
                episode_steps=episode_steps,
                env_kwargs=env_kwargs,
            )
            episode_steps = None  # make_env already truncates
        else:
            name = getattr(env, "__name__", type(env).__name__)

            def factory(seed: int | None, _f=env) -> EnvBase:
                out = _f()
                if seed is not None:
                    out.set_seed(seed)
                return out

        seeds = [None if seed is None else seed + i for i in range(num_envs)]
        if num_envs == 1:
            out = factory(seeds[0])
        elif isinstance(env, str) and not parallel:  # one vector env: no per-sub-env TensorDicts
            out = factory(seed, num_envs=num_envs)
        else:
            cls = ParallelEnv if parallel else SerialEnv
            out = cls(num_envs, [functools.partial(factory, s) for s in seeds])
            probe = functools.partial(factory, None)
        owned = True
    # new wrappers (auto_unwrap=False): never mutate an env instance the caller owns
    if "is_init" not in out.observation_spec.keys(True):
        out = TransformedEnv(out, InitTracker(), auto_unwrap=False)
    if episode_steps is not None:
        out = TransformedEnv(out, StepCounter(max_steps=episode_steps), auto_unwrap=False)
    return out, name, owned, probe


def collect_dataset(
    env: str | EnvBase | Callable[[], EnvBase],
    policy: str | TensorDictModuleBase = "correlated_noise",
    *,
    root: str | Path,
    num_episodes: int,
    episode_steps: int | None = None,
    num_envs: int = 1,
    parallel: bool = False,
    repo_id: str = "local/torchrl_goalplan",
    seed: int | None = 0,
    from_pixels: bool = False,
    image_size: int = 64,
    image_mode: str = "image",
    next_images: bool = False,
    fps: int | None = None,
    task: str | None = None,
    overwrite: bool = False,
    policy_kwargs: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    key_map: Mapping[str, NestedKey] | None = None,
    progress: bool = True,
    keep_episodes: bool = False,
    image_writer_threads: int = 0,
) -> CollectionResult:
    """Run a behaviour policy in one or several envs and write a LeRobot v3.0 dataset.

    Each sub-env runs its own episodes (reset when done, through
    :meth:`~torchrl.envs.EnvBase.step_and_maybe_reset`); a finished episode is written with
    :class:`~torchrl_goalplan.data.LeRobotWriter` at once, in the order episodes finish (by env
    index within a step). Unfinished episodes at the end are discarded. The writer is finalized
    in a ``finally`` block, so an interrupted collection (``KeyboardInterrupt`` or any
    exception, re-raised afterwards) leaves a loadable dataset with the episodes saved so far;
    the sidecar ``meta/torchrl_goalplan.json`` then says ``"complete": false``.

    Args:
        env: a task name for :func:`torchrl_goalplan.envs.make_env` (``"FetchReach-v4"``), a
            callable returning a TorchRL env, or an env instance (then ``num_envs`` must be 1).
        policy: a name of :data:`~torchrl_goalplan.data.POLICY_NAMES` or a TensorDict module.

    Keyword Args:
        root: dataset folder to create.
        num_episodes: episodes to save.
        episode_steps: episode length (``max_episode_steps`` of ``make_env``; for other envs a
            :class:`~torchrl.envs.StepCounter` truncates). ``None``: the env's default.
        num_envs: envs stepped together: for a task name, one batched env of
            :func:`~torchrl_goalplan.envs.make_env` (``num_envs=...``, a gymnasium vector env:
            the same episodes as a :class:`~torchrl.envs.SerialEnv`, several times faster);
            for a factory a :class:`~torchrl.envs.SerialEnv`; a
            :class:`~torchrl.envs.ParallelEnv` with ``parallel=True``.
        parallel: use worker processes.
        repo_id: LeRobot repo id (metadata only).
        seed: env ``i`` is seeded with ``seed + i``; the policy with ``seed``.
        from_pixels: record ``"pixels"`` and ``"goal_pixels"`` (env names only).
        image_size: image side (env names only).
        image_mode: ``"image"`` (lossless PNG) or ``"video"`` (AV1 mp4, lossy).
        next_images: also store next-step images (exact ``("next", "pixels")`` on loading
            without dropping frames, twice the image storage).
        fps: dataset fps; ``None`` infers ``1 / dt`` from the env (10 if unknown).
        task: task string of every frame; defaults to the env name.
        overwrite: replace an existing dataset at ``root``.
        policy_kwargs: keyword arguments of :func:`~torchrl_goalplan.data.make_policy`.
        env_kwargs: extra keyword arguments of ``make_env``.
        key_map: LeRobot feature -> TensorDict key; default :data:`DEFAULT_KEY_MAP`.
        progress: show a tqdm bar over episodes.
        keep_episodes: also return the saved episodes (for tests; keeps them in memory).
        image_writer_threads: threads for LeRobot's PNG writer.

    Returns:
        A :class:`CollectionResult`.

    Raises:
        FileExistsError: ``root`` exists and ``overwrite`` is False.
        ValueError: bad arguments.

    Examples:
        >>> import tempfile
        >>> from torchrl.envs import GymEnv
        >>> root = tempfile.mkdtemp() + "/pendulum"
        >>> res = collect_dataset(lambda: GymEnv("Pendulum-v1"), "uniform", root=root,
        ...                       num_episodes=2, episode_steps=5, progress=False)
        >>> res.num_episodes, res.num_frames
        (2, 10)
    """
    job = _CollectionJob(**locals())  # every argument by name: no other local exists yet
    return job.run()


@dataclass
class _CollectionJob:
    """The arguments of one :func:`collect_dataset` call, checked, and the collection itself."""

    env: str | EnvBase | Callable[[], EnvBase]
    policy: str | TensorDictModuleBase
    root: str | Path
    num_episodes: int
    episode_steps: int | None
    num_envs: int
    parallel: bool
    repo_id: str
    seed: int | None
    from_pixels: bool
    image_size: int
    image_mode: str
    next_images: bool
    fps: int | None
    task: str | None
    overwrite: bool
    policy_kwargs: Mapping[str, Any] | None
    env_kwargs: Mapping[str, Any] | None
    key_map: Mapping[str, NestedKey] | None
    progress: bool
    keep_episodes: bool
    image_writer_threads: int

    def __post_init__(self) -> None:
        """Refuses bad counts and an existing ``root`` (unless ``overwrite``)."""
        if self.num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {self.num_episodes}.")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}.")
        if self.episode_steps is not None and self.episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {self.episode_steps}.")
        self.root = Path(self.root)
        if self.root.exists() and not self.overwrite:
            raise FileExistsError(
                f"{self.root} already exists; pass overwrite=True (CLI: --overwrite) to replace it."
            )

    def run(self) -> CollectionResult:
        """Builds the env, the policy and the writer, collects, and always finalizes."""
        env_kwargs = dict(self.env_kwargs or {})
        policy_kwargs = dict(self.policy_kwargs or {})
        if self.policy == "ogbench_oracle":  # OGBench's navigate data: a new goal when one is hit
            env_kwargs.setdefault("dataset_type", "navigate")
        benv, env_name, owned, probe = _build_env(
            self.env,
            num_envs=self.num_envs,
            parallel=self.parallel,
            seed=self.seed,
            from_pixels=self.from_pixels,
            image_size=self.image_size,
            episode_steps=self.episode_steps,
            env_kwargs=env_kwargs,
        )
        writer = None
        interrupted = True
        saved: list[TensorDictBase] = []
        steps_taken = 0
        t0 = t_loop = time.perf_counter()
        try:
            if isinstance(self.env, EnvBase) and self.seed is not None:
                benv.set_seed(self.seed)
            policy_name, policy_mod = self._policy(benv, env_name, policy_kwargs)
            if len(benv.batch_size) > 1:
                raise ValueError(f"Envs with batch size {list(benv.batch_size)} are not supported.")
            metadata = {
                "env": env_name,
                "env_kwargs": env_kwargs,
                "from_pixels": self.from_pixels,
                "image_size": self.image_size if self.from_pixels else None,
                "policy": policy_name,
                "policy_kwargs": {k: v for k, v in policy_kwargs.items()},
                "seed": self.seed,
                "num_envs": self.num_envs,
                "episode_steps": self.episode_steps,
                "torchrl_goalplan_version": _package_version(),
            }
            writer = self._writer(benv, probe, env_name, metadata)
            steps_taken, t_loop = self._collect(benv, policy_mod, writer, env_name, saved)
            interrupted = False
        finally:
            if writer is not None:
                writer.finalize(complete=not interrupted)
            seconds = time.perf_counter() - t_loop
            if owned and not getattr(benv, "is_closed", False):
                benv.close()
        return CollectionResult(
            root=self.root,
            repo_id=self.repo_id,
            num_episodes=writer.num_episodes,
            num_frames=writer.num_frames,
            env_steps=steps_taken,
            seconds=seconds,
            setup_seconds=t_loop - t0,
            interrupted=False,
            episodes=saved,
        )

    def _policy(
        self, benv: EnvBase, env_name: str, policy_kwargs: dict[str, Any]
    ) -> tuple[str, TensorDictModuleBase]:
        """``(name, module)`` of the behaviour policy; fills ``policy_kwargs``' defaults in."""
        if not isinstance(self.policy, str):
            return type(self.policy).__name__, self.policy
        policy_kwargs.setdefault("seed", self.seed)
        if self.policy in ("scripted", "maze_waypoint", "ogbench_oracle"):  # task experts
            policy_kwargs.setdefault("task", env_name)
        return self.policy, make_policy(self.policy, benv, **policy_kwargs)

    def _writer(
        self,
        benv: EnvBase,
        probe: Callable[[], EnvBase] | None,
        env_name: str,
        metadata: dict[str, Any],
    ) -> LeRobotWriter:
        """The dataset's writer; its fps is ``fps``, else the env's (or ``probe``'s), else 10."""
        example = benv.fake_tensordict()
        if benv.batch_size:
            example = example[0]
        kmap = normalize_key_map(DEFAULT_KEY_MAP if self.key_map is None else self.key_map)
        fps = self.fps or _infer_fps(benv)
        if fps is None and probe is not None:
            probe_env = probe()
            fps = _infer_fps(probe_env)
            probe_env.close()
        return LeRobotWriter(
            self.root,
            example,
            repo_id=self.repo_id,
            fps=fps or 10,
            task=self.task or env_name,
            key_map=kmap,
            image_mode=self.image_mode,
            next_images=self.next_images,
            metadata=metadata,
            overwrite=self.overwrite,
            image_writer_threads=self.image_writer_threads,
        )

    def _collect(
        self,
        benv: EnvBase,
        policy_mod: TensorDictModuleBase,
        writer: LeRobotWriter,
        env_name: str,
        saved: list[TensorDictBase],
    ) -> tuple[int, float]:
        """Steps ``benv`` until ``num_episodes`` episodes are written.

        Returns ``(env steps taken, time of the first reset's end)``; with ``keep_episodes``
        the written episodes are appended to ``saved``.
        """
        batch_shape = benv.batch_size
        num_workers = max(1, math.prod(batch_shape))
        keys = list(writer.key_map.values())
        bar = progress_bar(
            total=self.num_episodes,
            desc=f"collect {env_name}",
            unit="ep",
            disable=not self.progress,
        )
        history: list[TensorDictBase] = []  # one [B] transition TensorDict per step
        offset = 0  # global step index of history[0]
        starts = [0] * num_workers  # global step index where each worker's episode began
        # a policy's own state (e.g. the correlated-noise filter) rides in the TensorDict;
        # ParallelEnv returns only the env's keys, so the collector carries the rest
        action_key = getattr(policy_mod, "action_key", "action")
        carry = [k for k in getattr(policy_mod, "out_keys", []) if k != action_key]
        steps_taken = 0
        td = benv.reset()
        t_loop = time.perf_counter()
        with bar, torch.no_grad():
            while writer.num_episodes < self.num_episodes:
                td = policy_mod(td)
                transition, td = benv.step_and_maybe_reset(td)
                for key in carry:
                    if key not in td.keys(True) and key in transition.keys(True):
                        td.set(key, transition.get(key))
                step = offset + len(history)
                history.append(transition.select(*keys).clone())
                steps_taken += num_workers
                done = transition.get(("next", "done")).reshape(num_workers)
                if not bool(done.any()):
                    continue
                stacked: dict[int, TensorDictBase] = {}
                for i in done.nonzero().flatten().tolist():
                    start = starts[i]
                    if start not in stacked:
                        stacked[start] = torch.stack(history[start - offset :], dim=-1)
                    block = stacked[start]
                    episode = block[i] if batch_shape else block
                    if writer.num_episodes < self.num_episodes:
                        writer.add_episode(episode)
                        bar.update(1)
                        if self.keep_episodes:
                            saved.append(episode)
                    starts[i] = step + 1
                cut = min(starts) - offset
                if cut > 0:
                    del history[:cut]
                    offset += cut
        return steps_taken, t_loop


def _package_version() -> str | None:
    try:
        return version("torchrl-goalplan")
    except Exception:  # noqa: BLE001 - not installed
        return None


def _parse_kv(items: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise argparse.ArgumentTypeError(f"Expected KEY=VALUE, got {item!r}.")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    """The ``torchrl-goalplan-collect`` argument parser."""
    p = argparse.ArgumentParser(
        prog="torchrl-goalplan-collect",
        description="Collect an offline goal-conditioned dataset with a behaviour policy and "
        "write it in LeRobot v3.0 format.",
    )
    p.add_argument("--env", required=True, help="task name of torchrl_goalplan.envs.make_env")
    p.add_argument("--episodes", type=int, required=True, help="episodes to save")
    p.add_argument("--episode-steps", type=int, default=None, help="episode length")
    p.add_argument("--policy", default="correlated_noise", choices=POLICY_NAMES)
    p.add_argument("--num-envs", type=int, default=1, help="envs stepped together")
    p.add_argument("--parallel", action="store_true", help="ParallelEnv instead of SerialEnv")
    p.add_argument("--root", required=True, help="dataset folder to create")
    p.add_argument("--repo-id", default="local/torchrl_goalplan")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pixels", action="store_true", help="record pixels and goal_pixels")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--image-mode", choices=("image", "video"), default="image")
    p.add_argument("--next-images", action="store_true", help="also store next-step images")
    p.add_argument("--fps", type=int, default=None)
    p.add_argument("--task", default=None, help="task string (default: the env name)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument(
        "--noise-std",
        type=float,
        nargs="+",
        default=None,
        help="correlated_noise: per-dimension std (one value or one per action dim)",
    )
    p.add_argument("--noise-beta", type=float, default=None, help="correlated_noise: beta")
    p.add_argument(
        "--policy-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra policy keyword argument (JSON value), repeatable",
    )
    p.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra make_env keyword argument (JSON value), repeatable",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; prints a one-line summary.

    Args:
        argv: arguments (default: ``sys.argv[1:]``).

    Returns:
        The exit status (0 on success).
    """
    args = build_parser().parse_args(argv)
    try:  # lerobot's per-episode `datasets` maps print progress bars; keep the output short
        import datasets  # lazy: seconds of start-up, only the command line needs it

        datasets.disable_progress_bars()
    except ImportError:  # pragma: no cover
        pass
    policy_kwargs = _parse_kv(args.policy_kwarg)
    if args.noise_std is not None:
        policy_kwargs["std"] = args.noise_std[0] if len(args.noise_std) == 1 else args.noise_std
    if args.noise_beta is not None:
        policy_kwargs["beta"] = args.noise_beta
    try:
        result = collect_dataset(
            args.env,
            args.policy,
            root=args.root,
            num_episodes=args.episodes,
            episode_steps=args.episode_steps,
            num_envs=args.num_envs,
            parallel=args.parallel,
            repo_id=args.repo_id,
            seed=args.seed,
            from_pixels=args.pixels,
            image_size=args.image_size,
            image_mode=args.image_mode,
            next_images=args.next_images,
            fps=args.fps,
            task=args.task,
            overwrite=args.overwrite,
            policy_kwargs=policy_kwargs,
            env_kwargs=_parse_kv(args.env_kwarg),
            progress=not args.no_progress,
        )
    except FileExistsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(result.summary())
    return 0


if __name__ == "__main__":  # the package imports this module: runpy would warn and run it twice
    raise SystemExit(
        "run `torchrl-goalplan collect ...` (or `python -m torchrl_goalplan.cli collect ...`)"
    )
