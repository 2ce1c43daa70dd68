"""The configs of MBOLD: the shared fields, the CEM section and the state recipe's config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from torchrl_goalplan.envs.adapters import default_metaworld_reset_config
from torchrl_goalplan.objectives.gc_distance import _check_reward_scheme
from torchrl_goalplan.recipes.config import ConfigError, RecipeConfig
from torchrl_goalplan.recipes.engine import TrainConfig

__all__ = ["CEMConfig", "FAMILIES", "METHODS", "MBOLDBaseConfig", "MBOLDConfig"]

METHODS = (
    "cem_distance", "cem_state_mse", "cem_temporal", "actor", "q_shooting", "gcbc", "random",
)  # fmt: skip
#: task families the state recipe runs on (a generic "robotics" GoalEnv has no goal images and
#: no known reset structure, but nothing here needs them: it is allowed too)
FAMILIES = ("metaworld", "fetch", "pointmaze", "antmaze", "robotics", "ogbench")


@dataclass
class MBOLDBaseConfig(TrainConfig):
    """The fields MBOLD's recipes share (states and images): data, distance, predictor, tests.

    The recipes' configs (:class:`MBOLDConfig`,
    :class:`~torchrl_goalplan.recipes.mbold_images.MBOLDImagesConfig`) add their own fields and
    checks; a recipe that gives a field another default or doc declares it again.
    """

    task: str = "reach-v3"
    "Task id of torchrl_goalplan.envs.make_env."
    dataset_root: str = ""
    "LeRobot dataset folder; collected there if missing ('' -> <run_dir>/dataset)."
    num_episodes: int = 2000
    "Random episodes collected when the dataset does not exist (MBOLD: 10,000)."
    episode_steps: int = 30
    "Steps per collected episode (MBOLD: 30)."
    collect_envs: int = 1
    "Envs stepped together while collecting."
    distance_batch_size: int = 64
    "Relabelled transitions per distance update (MBOLD: 64)."
    distance_lr: float = 3e-4
    "Adam lr of critics and actor (MBOLD: 3e-4)."
    alpha_lr: float = 1e-3
    "Adam lr of the CQL log-alpha (MBOLD: 1e-3)."
    gamma: float = 0.8
    "Discount (MBOLD: 0.8); below 0.9 for the (1, 10) rewards to encode distances."
    cql_tau: float = 3.0
    "Lagrangian CQL slack (MBOLD: 3.0, tuned with the (1, 10) rewards)."
    polyak: float = 0.995
    "SoftUpdate eps of the target networks (MBOLD: 0.995)."
    policy_delay: int = 1
    "Actor update every N critic updates (MBOLD's code: 1)."
    geometric_p: float = 0.3
    "p of the geometric future offset of positive goals (MBOLD: 0.3)."
    negative_fraction: float = 0.5
    "Fraction of proprio nearest-neighbour negative goals per batch (MBOLD: 0.5)."
    predictor_batch_size: int = 64
    "Windows of horizon + 1 steps per predictor update."
    predictor_lr: float = 1e-3
    "Adam lr of the predictor."
    num_goals: int = 100
    "Fixed test goals (MBOLD: 100)."
    goal_seed: int = 1234
    "Seed of the test goals (held out: not the collection seed)."
    eval_envs: int = 10
    "Envs stepped together during evaluation."
    eval_steps: int = 30
    "Steps per test episode (MBOLD: 30)."
    shooting_actions: int = 100
    "Uniform actions per step of q_shooting (MBOLD C.3: 100)."
    heatmap: bool = True
    "Write MBOLD's figure-6 heatmap of the distances around test goal 0 (distance_heatmap.png)."
    heatmap_half_width: float = 0.1
    "Half width (m) of the heatmap's x-y grid."


@dataclass
class CEMConfig(RecipeConfig):
    """The CEM planner's section of a config, read by :func:`~.policies.make_cem_planner`."""

    cem_candidates: int = 200
    "CEM samples per iteration (MBOLD: 200)."
    cem_iterations: int = 3
    "CEM iterations (MBOLD: 3)."
    cem_elites: int = 10
    "CEM elites (MBOLD: 10)."
    cem_horizon: int = 13
    "Planned actions = predictor horizon (MBOLD: 13)."
    cem_replan_every: int = 6
    "Actions executed per plan (MBOLD: 6)."
    cem_beta: float = 0.5
    "Correlated-noise coefficient of the CEM samples."
    cem_bf16: bool = False
    "Plan under bfloat16 autocast (faster only with native bfloat16 matmuls: GPUs, AMX CPUs)."

    def validate(self) -> None:
        """Check the CEM fields, then the rest of the config.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        if not 2 <= self.cem_elites <= self.cem_candidates:
            raise ConfigError(
                f"cem_elites must be in [2, cem_candidates = {self.cem_candidates}], "
                f"got {self.cem_elites}"
            )


@dataclass
class MBOLDConfig(CEMConfig, MBOLDBaseConfig):
    """MBOLD on flat states of any goal task; defaults are MBOLD's where it has one."""

    task: str = "reach-v3"
    "Task id of torchrl_goalplan.envs.make_env (any state task; MBOLD's are Meta-World's)."
    dataset_root: str = ""
    "LeRobot dataset folder; collected there if missing ('' -> <run_dir>/dataset). A path "
    "ending in .npz is an OGBench dataset file (read, never collected)."
    noise_std: tuple[float, ...] | None = None
    "Std of the correlated-noise collection policy, 1 or action_dim values (None: its default)."
    reset_hand_z: float | None = None
    "Meta-World initial hand height (m) of collection, test goals and evaluation (None: default)."
    reset_obj_offset: float | None = None
    "push: the puck resets within +-this (m) of the hand's initial xy (None: the env default)."
    distance_cells: tuple[int, ...] = (256, 256)
    "Hidden widths of the critics and the actor."
    reward_scheme: tuple[float, float] = (1.0, 10.0)
    "(r_step, r_goal) of the distance's MDP: (1, 10) MBOLD's code, (0, 1) the paper's."
    random_goal_fraction: float = 0.0
    "Part of negative_fraction drawn uniformly from the whole dataset instead (not MBOLD's: 0)."
    goal_max_offset: int = 0
    "Future goals (the distance's and actor's positives, the gcbc / cem_temporal pairs) at most "
    "this many steps ahead (0: up to the episode's end); for waypoints."
    train_success: Literal["exact", "threshold"] = "exact"
    "Goal indicator: exact (next state's achieved goal equals the goal, MBOLD) or threshold."
    relative_goal: bool = True
    "Also feed (goal - achieved goal in the state) / 1 cm to critics and actor (not MBOLD's)."
    input_norm: bool = True
    "Standardise state and goal with the dataset's statistics before the MLPs (not MBOLD's)."
    predictor_cells: tuple[int, ...] = (256, 256)
    "Hidden widths of the residual state predictor."
    impl: Literal["fused", "modules"] = "fused"
    "Update path: fused (plain tensors on the loss modules' parameters) or modules (reference)."
    compile: bool = False
    "torch.compile the fused distance losses (needs impl fused)."
    methods: tuple[str, ...] = ("cem_distance", "cem_state_mse", "actor", "q_shooting")
    "Evaluated: cem_distance, cem_state_mse, cem_temporal, actor, q_shooting, gcbc, random."
    cem_init_std: tuple[float, ...] | None = None
    "CEM's initial std per action dim (None: MBOLD's 0.6, 0.6, 0.3, 0.3 for 4-d actions, else 0.6)."
    temporal_maxdist: float = 10.0
    "cem_temporal: clip of the regressed step count (MBOLD C.2: 10)."
    temporal_cells: tuple[int, ...] = (256,) * 5
    "cem_temporal: hidden widths of the regression MLP (MBOLD C.2: 5 x 256, batch norm)."
    test_goal_horizon: int | None = None
    "Steps of the random rollouts that make test goals (None: episode length; object tasks 60)."

    presets = {
        "quick": {"num_episodes": 200, "steps": 3000, "checkpoint_every": 1000, "num_goals": 20},
        "paper": {"num_episodes": 10000, "steps": 100_000, "checkpoint_every": 5000},
        # OGBench's navigate tasks (docs/ogbench.md): its datasets (collected beforehand) and
        # protocol (its 5 tasks, 1000-step episodes, success = reached at any step), 10
        # episodes per task instead of 50 (CEM's cost). Changed from MBOLD's 30-step tasks so
        # the distance spans a maze: gamma 0.99 (OGBench's value methods), the paper's (0, 1)
        # rewards with CQL's slack scaled to their Q range (3.0 x 1 / 5), future goals at
        # p = 1 - gamma (mean offset 100 steps, not 3); batch 256 (updates are overhead-bound).
        # Measured (docs/ogbench.md): that slack cannot be met (the CQL gap of a Q that is flat
        # in the action is log of the action box's volume, log 4 = 1.39 for 2-d actions), so
        # CQL's alpha grows to ~1e3 and Q sinks below 0 on the data; Q still ranks states by
        # distance (the planners rank by it). Kept as the table in the docs ran it.
        "ogbench": {
            "task": "pointmaze-medium-navigate-v0",
            "episode_steps": 1000,
            "eval_steps": 1000,
            "gamma": 0.99,
            "reward_scheme": (0.0, 1.0),
            "cql_tau": 0.6,
            "geometric_p": 0.01,
            "distance_batch_size": 256,
            "steps": 10_000,
            "log_every": 500,
            "checkpoint_every": 5000,
            "keep_checkpoints": 20,
            "num_goals": 50,
            "eval_envs": 50,
            "methods": ("cem_distance", "actor"),
            "heatmap": False,
        },
    }

    def validate(self) -> None:
        """Check the fields.

        Raises:
            ConfigError: naming the field.
        """
        super().validate()
        spec = self.check_task(*FAMILIES)
        if spec.resets != "mbold" and (
            self.reset_hand_z is not None or self.reset_obj_offset is not None
        ):
            raise ConfigError(
                f"reset_hand_z and reset_obj_offset change MBOLD's Meta-World resets; "
                f"{self.task} has none"
            )
        if self.cem_init_std is not None and (
            len(self.cem_init_std) not in (1, spec.action_dim) or min(self.cem_init_std) <= 0
        ):
            raise ConfigError(
                f"cem_init_std needs 1 or {spec.action_dim} positive values, got "
                f"{self.cem_init_std}"
            )
        self.check_choices("methods", METHODS, allow_empty=True)
        try:  # the loss's own check, as a ConfigError before anything is built
            _check_reward_scheme(self.gamma, tuple(self.reward_scheme))
        except ValueError as err:
            raise ConfigError(str(err)) from err
        if not 0.0 <= self.negative_fraction <= 1.0:
            raise ConfigError(f"negative_fraction must be in [0, 1], got {self.negative_fraction}")
        if not 0.0 <= self.random_goal_fraction <= self.negative_fraction:
            raise ConfigError(
                f"random_goal_fraction must be in [0, negative_fraction = "
                f"{self.negative_fraction}], got {self.random_goal_fraction}"
            )
        if self.reset_obj_offset is not None and self.reset_obj_offset <= 0:
            raise ConfigError(f"reset_obj_offset must be > 0, got {self.reset_obj_offset}")
        if self.heatmap_half_width <= 0:
            raise ConfigError(f"heatmap_half_width must be > 0, got {self.heatmap_half_width}")
        self.check_at_least(0, "goal_max_offset")
        if not 0.0 < self.geometric_p < 1.0:
            raise ConfigError(f"geometric_p must be in (0, 1), got {self.geometric_p}")
        if self.noise_std is not None and (
            len(self.noise_std) not in (1, spec.action_dim) or min(self.noise_std) < 0
        ):
            raise ConfigError(
                f"noise_std needs 1 or {spec.action_dim} non-negative values, got {self.noise_std}"
            )
        if self.cem_horizon + 1 > self.episode_steps:
            raise ConfigError(
                f"cem_horizon + 1 = {self.cem_horizon + 1} does not fit in "
                f"{self.episode_steps}-step episodes (episode_steps)"
            )
        if not 1 <= self.cem_replan_every <= self.cem_horizon:  # checked before training
            raise ConfigError(
                f"cem_replan_every must be in [1, cem_horizon = {self.cem_horizon}], "
                f"got {self.cem_replan_every}"
            )
        if self.compile and self.impl != "fused":
            raise ConfigError("compile needs impl: fused (the loss modules do not compile well)")
        self.check_at_least(
            1, "distance_batch_size", "predictor_batch_size", "num_goals", "eval_envs"
        )

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """Reset overrides passed to ``make_env`` and the test-goal generator ({}: defaults)."""
        kwargs: dict[str, Any] = {}
        if self.reset_hand_z is not None:
            base = default_metaworld_reset_config(self.task)
            kwargs["hand_low"] = [*base.hand_low[:2], self.reset_hand_z]
            kwargs["hand_high"] = [*base.hand_high[:2], self.reset_hand_z]
        if self.reset_obj_offset is not None:
            kwargs["obj_offset"] = self.reset_obj_offset
        return kwargs
