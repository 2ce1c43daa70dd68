"""A noisy waypoint controller for PointMaze: D4RL maze2d-style behaviour data.

D4RL's ``maze2d`` datasets (Fu et al. 2020, "D4RL: Datasets for Deep Data-Driven Reinforcement
Learning", https://arxiv.org/abs/2004.07219) were collected by a planner that picks a random
target cell, finds the shortest cell path to it (breadth-first search over the free cells of the
maze), follows the path's cell centres with a PD controller and picks a new random target when
it gets there; Gaussian noise on the actions makes the data imperfect. Long episodes of this
controller wander over the whole maze, which makes them good data for goal relabelling (every
free cell is visited, from many directions).

:class:`MazeWaypointPolicy` is that controller as a TorchRL policy: it reads the ball's
``(x, y, vx, vy)`` from ``"observation"`` and writes ``"action"`` in ``[-1, 1]``; it keeps one
target cell per environment of the batch and draws a new one when the episode restarts
(``"is_init"``, from :class:`~torchrl.envs.InitTracker`, which
:func:`~torchrl_goalplan.envs.make_env` adds) or when the target is reached. Everything is
vectorised over the batch: the next cell on the shortest path is a lookup in a precomputed
``(cells, cells)`` next-hop table. It can be passed as the policy of
:func:`~torchrl_goalplan.data.collect_dataset`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_goalplan._sampling import make_generator

__all__ = ["MazeGeometry", "MazeWaypointPolicy", "OGBenchOraclePolicy"]


# OGBench's BFS oracle looks at the neighbours in this order and keeps the first best one
_OGBENCH_NEIGHBOURS = ((-1, 0), (0, -1), (1, 0), (0, 1))


class MazeGeometry:
    """The free cells of a maze map, their centres and the shortest-path next-hop table.

    Coordinates follow gymnasium-robotics' ``Maze``: cell ``(row, col)`` has its centre at
    ``x = (col + 0.5) s - W s / 2``, ``y = H s / 2 - (row + 0.5) s`` for a map of ``H`` rows,
    ``W`` columns and cell size ``s`` (``maze_size_scaling``, 1 for PointMaze).

    With ``layout="ogbench"`` the coordinates are OGBench's instead (Park et al. 2024,
    ``ogbench.locomaze``): cell ``(i, j)`` has its centre at ``x = j s - offset_x``,
    ``y = i s - offset_y`` (``s = 4``, offsets 4), and ``next_hop`` breaks ties between equally
    short paths as OGBench's oracle does (the first of up, left, down, right).

    Args:
        maze_map: rows of the map; ``1`` is a wall, anything else (``0``, ``"g"``, ``"r"``,
            ``"c"``) a free cell.
        cell_size: ``maze_size_scaling`` (OGBench: ``maze_unit``).
        layout: ``"gymnasium_robotics"`` or ``"ogbench"``.
        offset: OGBench's ``(offset_x, offset_y)`` (``layout="ogbench"`` only).

    Attributes:
        cells: ``(C, 2)`` int64 ``(row, col)`` of the free cells.
        centers: ``(C, 2)`` float32 ``(x, y)`` centres of the free cells.
        next_hop: ``(C, C)`` int64; ``next_hop[target, current]`` is the free cell after
            ``current`` on a shortest 4-connected path to ``target`` (``target`` itself when
            ``current == target``).
        distance: ``(C, C)`` int64 path lengths in cells (``-1``: unreachable).

    Raises:
        ValueError: empty or ragged map, or no free cell.

    Examples:
        >>> geo = MazeGeometry([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]])
        >>> geo.centers.tolist()
        [[-0.5, 0.0], [0.5, 0.0]]
        >>> geo.cell_index(torch.tensor([[0.6, 0.1]])).tolist()
        [1]
        >>> int(geo.distance[0, 1]), int(geo.next_hop[1, 0])
        (1, 1)
    """

    def __init__(
        self,
        maze_map: Sequence[Sequence[int | str]],
        cell_size: float = 1.0,
        *,
        layout: str = "gymnasium_robotics",
        offset: tuple[float, float] = (4.0, 4.0),
    ):
        if layout not in ("gymnasium_robotics", "ogbench"):
            raise ValueError(f"layout must be 'gymnasium_robotics' or 'ogbench', got {layout!r}")
        self.layout = layout
        self.offset = (float(offset[0]), float(offset[1]))
        rows = [list(r) for r in maze_map]
        if not rows or not rows[0] or any(len(r) != len(rows[0]) for r in rows):
            raise ValueError("maze_map must be a non-empty rectangular list of rows")
        if cell_size <= 0:
            raise ValueError(f"cell_size must be positive, got {cell_size}")
        self.height, self.width = len(rows), len(rows[0])
        self.cell_size = float(cell_size)
        free = [[str(v) != "1" for v in r] for r in rows]
        cells = [(i, j) for i in range(self.height) for j in range(self.width) if free[i][j]]
        if not cells:
            raise ValueError("maze_map has no free cell")
        self.cells = torch.tensor(cells, dtype=torch.long)
        s = self.cell_size
        if layout == "ogbench":
            x = self.cells[:, 1].float() * s - self.offset[0]
            y = self.cells[:, 0].float() * s - self.offset[1]
        else:
            x = (self.cells[:, 1].float() + 0.5) * s - self.width * s / 2
            y = self.height * s / 2 - (self.cells[:, 0].float() + 0.5) * s
        self.centers = torch.stack([x, y], dim=-1)
        index = {c: k for k, c in enumerate(cells)}
        # grid -> free-cell index (-1 for walls), for the position lookup
        self._grid = torch.full((self.height, self.width), -1, dtype=torch.long)
        for k, (i, j) in enumerate(cells):
            self._grid[i, j] = k
        n = len(cells)
        next_hop = torch.arange(n).repeat(n, 1)  # next_hop[t, c]
        distance = torch.full((n, n), -1, dtype=torch.long)
        for t, (ti, tj) in enumerate(cells):  # BFS from every target (the map is tiny)
            distance[t, t] = 0
            queue = deque([(ti, tj)])
            while queue:
                ci, cj = queue.popleft()
                cur = index[(ci, cj)]
                for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    nb = index.get((ci + di, cj + dj))
                    if nb is not None and distance[t, nb] < 0:
                        distance[t, nb] = distance[t, cur] + 1
                        next_hop[t, nb] = cur  # one step from nb towards t
                        queue.append((ci + di, cj + dj))
        if layout == "ogbench":  # OGBench's tie-break: first best neighbour, in its order
            for t in range(n):
                for c, (ci, cj) in enumerate(cells):
                    best = c
                    for di, dj in _OGBENCH_NEIGHBOURS:
                        nb = index.get((ci + di, cj + dj))
                        if nb is not None and 0 <= distance[t, nb] < distance[t, best]:
                            best = nb
                    next_hop[t, c] = best
        self.next_hop = next_hop
        self.distance = distance

    @classmethod
    def from_env(cls, env) -> MazeGeometry:
        """Reads the map of a gymnasium-robotics maze env (or any wrapper / TorchRL env of it).

        Args:
            env: a gymnasium ``Maze`` env, a wrapper of it, or a TorchRL env built by
                :func:`~torchrl_goalplan.envs.make_env` (its ``base_env._env``).

        Returns:
            The geometry of ``env.unwrapped.maze``.

        Raises:
            TypeError: when no maze can be found.
        """
        gym_env = env
        for attr in ("base_env", "_env"):  # TransformedEnv -> GymWrapper -> gymnasium env
            gym_env = getattr(gym_env, attr, gym_env)
        maze = getattr(getattr(gym_env, "unwrapped", None), "maze", None)
        if maze is None:
            raise TypeError(f"{type(env).__name__} has no gymnasium-robotics maze")
        return cls(maze.maze_map, maze.maze_size_scaling)

    @classmethod
    def from_ogbench_env(cls, env) -> MazeGeometry:
        """Reads the map of an OGBench maze.

        Any of :class:`~torchrl_goalplan.envs.OGBenchMazeGoalEnv`, the TorchRL env around it, or
        OGBench's own env.

        Args:
            env: the env.

        Returns:
            The geometry, in OGBench's layout.

        Raises:
            TypeError: when no OGBench maze can be found.
        """
        gym_env = env
        for attr in ("base_env", "_env"):
            gym_env = getattr(gym_env, attr, gym_env)
        u = getattr(gym_env, "unwrapped", None)
        if getattr(u, "maze_map", None) is None or not hasattr(u, "_maze_unit"):
            raise TypeError(f"{type(env).__name__} has no OGBench maze")
        return cls(
            u.maze_map.tolist(), u._maze_unit, layout="ogbench", offset=(u._offset_x, u._offset_y)
        )

    def cell_index(self, xy: torch.Tensor) -> torch.Tensor:
        """Free-cell index of positions ``(..., 2)`` (inside a wall: the nearest free centre).

        Args:
            xy: positions.

        Returns:
            ``(...)`` int64 indices into :attr:`cells`.
        """
        s = self.cell_size
        if self.layout == "ogbench":
            col = torch.floor((xy[..., 0] + self.offset[0] + 0.5 * s) / s).long()
            row = torch.floor((xy[..., 1] + self.offset[1] + 0.5 * s) / s).long()
        else:
            col = torch.floor((xy[..., 0] + self.width * s / 2) / s).long()
            row = torch.floor((self.height * s / 2 - xy[..., 1]) / s).long()
        col, row = col.clamp(0, self.width - 1), row.clamp(0, self.height - 1)
        k = self._grid.to(xy.device)[row, col]
        nearest = torch.cdist(xy.reshape(-1, 2).float(), self.centers.to(xy.device)).argmin(-1)
        return torch.where(k >= 0, k, nearest.reshape(k.shape))


class MazeWaypointPolicy(TensorDictModuleBase):
    """Noisy PD waypoint controller over a maze's shortest cell paths (D4RL maze2d data).

    At every step, with ``c`` the ball's cell and ``t`` the environment's target cell, the
    waypoint is the centre of ``next_hop[t, c]`` (the target's centre once in the target cell),
    and the action is ``clip(kp (w - p) - kd v + noise, -1, 1)``, ``noise ~ N(0, noise_std^2)``.
    When the ball is within ``reach_radius`` of the target centre (or the episode restarts) a new
    target cell is drawn uniformly among the free cells other than the current one.

    Args:
        geometry: the maze, e.g. :meth:`MazeGeometry.from_env`.

    Keyword Args:
        kp: proportional gain (D4RL's waypoint controller: 10).
        kd: derivative gain on the velocity (D4RL: 1).
        noise_std: std of the Gaussian action noise (exploration; 0 for the clean controller).
        reach_radius: distance to the target centre at which a new target is drawn (m).
        min_target_distance: new targets are drawn among cells at least this many cells away
            along the maze (falls back to any other cell when there is none).
        seed: seed of the policy's own generator (targets and noise).
        observation_key: key of the ``(x, y, vx, vy)`` observation.
        action_key: where the action is written.
        init_key: the episode-start flag (``None``: never reset the targets from the data).

    Examples:
        >>> from tensordict import TensorDict
        >>> geo = MazeGeometry([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]])
        >>> policy = MazeWaypointPolicy(geo, noise_std=0.0, seed=0)
        >>> td = TensorDict({"observation": torch.tensor([[-0.5, 0.0, 0.0, 0.0]]),
        ...                  "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])
        >>> policy(td)["action"].tolist()   # pushes right, to the only other cell
        [[1.0, 0.0]]
    """

    def __init__(
        self,
        geometry: MazeGeometry,
        *,
        kp: float = 10.0,
        kd: float = 1.0,
        noise_std: float = 0.3,
        reach_radius: float = 0.2,
        min_target_distance: int = 1,
        seed: int | None = 0,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        init_key: NestedKey | None = "is_init",
    ) -> None:
        super().__init__()
        if noise_std < 0 or reach_radius <= 0:
            raise ValueError(
                f"need noise_std >= 0 and reach_radius > 0, got {noise_std}, {reach_radius}"
            )
        if geometry.cells.shape[0] < 2:
            raise ValueError("the maze needs at least two free cells")
        self.geometry = geometry
        self.kp, self.kd = float(kp), float(kd)
        self.noise_std = float(noise_std)
        self.reach_radius = float(reach_radius)
        self.min_target_distance = int(min_target_distance)
        self.observation_key, self.action_key, self.init_key = (
            observation_key,
            action_key,
            init_key,
        )
        self.in_keys = [observation_key] + ([init_key] if init_key is not None else [])
        self.out_keys = [action_key]
        self.generator = make_generator(seed)
        self.target: torch.Tensor | None = None  # (B,) target cell per env
        self.targets_reached = 0  # counter, for diagnostics

    def set_seed(self, seed: int) -> None:
        """Reseeds the policy's generator."""
        self.generator.manual_seed(int(seed))

    def _draw_targets(self, current: torch.Tensor) -> torch.Tensor:
        """A random target cell per entry of ``current``, far enough along the maze."""
        dist = self.geometry.distance[:, current].T  # (B, C): cells from current to each
        ok = dist >= max(self.min_target_distance, 1)
        ok = torch.where(ok.any(-1, keepdim=True), ok, dist != 0)
        scores = torch.rand(ok.shape, generator=self.generator).masked_fill(~ok, -1.0)
        return scores.argmax(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes one action per entry of ``tensordict`` (any batch size)."""
        obs = tensordict.get(self.observation_key)
        batch = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1]).float().cpu()
        pos, vel = flat[:, :2], flat[:, 2:4]
        geo = self.geometry
        current = geo.cell_index(pos)
        n = flat.shape[0]
        reset = torch.zeros(n, dtype=torch.bool)
        if self.target is None or self.target.shape[0] != n:
            reset[:] = True
            self.target = torch.zeros(n, dtype=torch.long)
        if self.init_key is not None:
            init = tensordict.get(self.init_key, None)
            if init is not None:
                reset |= init.reshape(n).cpu().bool()
        reached = (pos - geo.centers[self.target]).norm(dim=-1) < self.reach_radius
        self.targets_reached += int((reached & ~reset).sum())
        redraw = reset | reached
        if redraw.any():
            self.target = torch.where(redraw, self._draw_targets(current), self.target)
        hop = geo.next_hop[self.target, current]
        waypoint = geo.centers[hop]
        action = self.kp * (waypoint - pos) - self.kd * vel
        if self.noise_std > 0:
            action = action + self.noise_std * torch.randn(action.shape, generator=self.generator)
        action = action.clamp(-1.0, 1.0).to(obs.dtype).to(obs.device)
        tensordict.set(self.action_key, action.reshape(*batch, -1))
        return tensordict


class OGBenchOraclePolicy(TensorDictModuleBase):
    """OGBench's noisy BFS oracle for PointMaze ``navigate`` data (Park et al. 2024).

    OGBench's recipe for ``pointmaze-*-navigate-v0``: the action is the unit vector from the
    point to the centre of the next cell on a shortest cell path to the goal's cell (the goal
    cell's own centre once there), plus Gaussian noise of std ``noise_std`` (0.5), clipped to
    ``[-1, 1]``. The goal is the env's ``"desired_goal"``; the ``navigate`` env
    (``make_env(..., dataset_type="navigate")``) replaces it with a new random goal whenever it
    is reached. Vectorised over the batch: one next-hop lookup per env.

    Args:
        geometry: the maze in OGBench's layout (:meth:`MazeGeometry.from_ogbench_env`).

    Keyword Args:
        noise_std: std of the Gaussian action noise (OGBench's navigate datasets: 0.5).
        seed: seed of the policy's generator (the noise).
        observation_key: observation whose first two entries are the point's xy.
        goal_key: the goal xy.
        action_key: where the action is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> geo = MazeGeometry([[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]], 4.0, layout="ogbench")
        >>> policy = OGBenchOraclePolicy(geo, noise_std=0.0)
        >>> td = TensorDict({"observation": torch.tensor([[0.0, 0.0]]),
        ...                  "desired_goal": torch.tensor([[4.0, 0.0]])}, [1])
        >>> policy(td)["action"].round(decimals=4).tolist()   # to the next cell's centre (4, 0)
        [[1.0, 0.0]]
    """

    def __init__(
        self,
        geometry: MazeGeometry,
        *,
        noise_std: float = 0.5,
        seed: int | None = 0,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "desired_goal",
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if geometry.layout != "ogbench":
            raise ValueError("OGBenchOraclePolicy needs a geometry in OGBench's layout")
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.geometry = geometry
        self.noise_std = float(noise_std)
        self.observation_key, self.goal_key, self.action_key = observation_key, goal_key, action_key
        self.in_keys = [observation_key, goal_key]
        self.out_keys = [action_key]
        self.generator = make_generator(seed)

    def set_seed(self, seed: int) -> None:
        """Reseeds the policy's generator."""
        self.generator.manual_seed(int(seed))

    def direction(self, xy: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The noiseless oracle action: unit vector to the next cell centre, ``(..., 2)``.

        Args:
            xy: positions ``(..., 2)``.
            goal: goal positions ``(..., 2)``.

        Returns:
            ``(..., 2)`` float32 directions.
        """
        geo = self.geometry
        xy, goal = xy.float().cpu(), goal.float().cpu()
        hop = geo.next_hop[geo.cell_index(goal), geo.cell_index(xy)]
        d = geo.centers[hop] - xy
        return d / (d.norm(dim=-1, keepdim=True) + 1e-6)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes one action per entry of ``tensordict`` (any batch size)."""
        obs = tensordict.get(self.observation_key)
        action = self.direction(obs[..., :2], tensordict.get(self.goal_key)[..., :2])
        if self.noise_std > 0:
            noise = torch.randn(action.shape, generator=self.generator)
            action = action + self.noise_std * noise
        tensordict.set(self.action_key, action.clamp(-1.0, 1.0).to(obs.dtype).to(obs.device))
        return tensordict
