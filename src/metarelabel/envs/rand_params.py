"""Randomised-dynamics task families (rand_param_envs conventions) and DRaT's point robot with mass and damping.

The randomisation itself (rand_param_envs multipliers ``base ** U(-L, L)`` on body masses, inertias, dof dampings and
sliding frictions; the task vector of their exponents) is :class:`~metarelabel.envs.mixins.RandParamsMixin`, which
``ant-goal-params-sparse`` (:mod:`~metarelabel.envs.ant`), ``reacher3d-goal-params`` and
``humanoid-goal-params-sparse`` share with the families here.

Families:

* ``hopper-params`` / ``walker2d-params`` (PEARL/MIER ``hopper-/walker-rand-params``): dense reward only;
  ``walker2d-params`` also has MIER's out-of-distribution split (``split="mier-ood"``, :data:`WALKER2D_PARAMS_SPLITS`);
* ``point-robot-params`` (DRaT): a pure-numpy point robot with inertia, whose mass and damping vary (no MuJoCo).

No family here has a hindsight task: a transition does not reveal the dynamics parameters that produced it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from metarelabel.envs.base import BatchedEnv, StepResult, TaskSplit
from metarelabel.envs.helpers import (
    DYNAMICS_NO_HINDSIGHT,
    check_bool,
    check_finite,
    check_fraction,
    check_positive_int,
    goal_reward,
    last_dim,
    never_terminates,
    task_count,
)
from metarelabel.envs.mixins import HindsightGoalMixin, RandParamsMixin, SustainedSuccessMixin
from metarelabel.envs.mujoco_base import HealthyTerminationMixin

if TYPE_CHECKING:
    import mujoco

# --------------------------------------------------------------------------------------------- hopper / walker

HOPPER_PARAMS_SPLITS: dict[str, dict[str, Any]] = {
    "pearl": {"n_train": 40, "n_test": 10, "test_shift": None},
}
"""``pearl``: PEARL/MIER ``hopper-rand-params``, train and test exponents ~ U(-L, L), 40 / 10."""
WALKER2D_PARAMS_SPLITS: dict[str, dict[str, Any]] = {
    "pearl": {"n_train": 40, "n_test": 10, "test_shift": None},
    "mier-ood": {"n_train": 40, "n_test": 20, "test_shift": 5.0},
}
"""``pearl``: PEARL/MIER ``walker-rand-params`` (``configs/envs/benchmarks/``), train and test exponents ~ U(-L, L),
40 / 10. ``mier-ood``: MIER's OOD setting (``configs/envs/ood/walker-rand-params.json``, ``task_mode="ood"``): 40
train tasks as ``pearl``, then 20 test tasks whose every multiplier is ``|N(mu + 5 sd, sd)|`` over the train tasks'
multipliers of that element (:meth:`~metarelabel.envs.mixins.RandParamsMixin.sample_shifted_params`)."""


class _PlanarParams(SustainedSuccessMixin, HealthyTerminationMixin, RandParamsMixin):
    """rand_param_envs' Hopper/Walker2d: forward running under randomised dynamics.

    Observation: ``qpos[1:]``, ``clip(qvel, -10, 10)`` (rand_param_envs), then the torso x ``qpos[0]`` (last), which
    the reward needs and the reference read from the simulator. Reward (``dense``): ``(x' - x) / dt + 1 - 1e-3
    ||a||^2``. ``frame_skip = 4`` for both robots (rand_param_envs' ``RandomEnv`` hard-codes it), ``dt = 0.008``.
    Initial state ``qpos0 + U(-5e-3, 5e-3)``, ``qvel = U(-5e-3, 5e-3)``. Success of a step: ``v_x >
    success_speed`` (1 m/s); of an episode: on at least ``success_fraction`` of the second half's steps, so the
    robot kept moving forward and did not fall (steps after a termination count as failed).
    """

    frame_skip: ClassVar[int] = 4
    timestep: ClassVar[float] = 0.002
    reset_noise_qpos: ClassVar[float] = 5e-3
    reset_noise_qvel: ClassVar[float] = 5e-3
    qvel_noise: ClassVar[Literal["normal", "uniform"]] = "uniform"
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 40
    default_n_test: int = 10
    nq: ClassVar[int]
    splits: ClassVar[dict[str, dict[str, Any]]]

    def __init__(
        self,
        *,
        split: str = "pearl",
        log_scale_limit: float = 3.0,
        ctrl_cost_weight: float = 1e-3,
        alive_bonus: float = 1.0,
        terminate_when_unhealthy: bool = True,
        success_speed: float = 1.0,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            split: a key of the family's ``splits`` (``pearl``; the walker also ``mier-ood``).
            log_scale_limit: ``L`` of the multipliers ``base ** U(-L, L)`` (rand_param_envs/PEARL: 3).
            ctrl_cost_weight: weight of ``||a||^2`` (1e-3).
            alive_bonus: per-step bonus (1).
            terminate_when_unhealthy: end episodes on an unhealthy state (rand_param_envs/Gymnasium: True).
            success_speed: forward speed (m/s) above which a step counts as a success.
            success_fraction: least share of the second half's steps that must succeed for an episode to succeed.
            horizon: episode length (PEARL: 200).

        Raises:
            ValueError: on an unknown split or an invalid number.
        """
        if split not in self.splits:
            raise ValueError(f"unknown split {split!r} for {self.name}; allowed: {', '.join(self.splits)}")
        self.split = split
        self.default_n_train = self.splits[split]["n_train"]
        self.default_n_test = self.splits[split]["n_test"]
        self.log_scale_limit = check_finite(log_scale_limit, "log_scale_limit", non_negative=True)
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.alive_bonus = check_finite(alive_bonus, "alive_bonus")
        self.terminate_when_unhealthy = check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.success_speed = check_finite(success_speed, "success_speed")
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Nothing: the observation reads ``qpos`` and ``qvel`` only."""

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[qpos[1:], clip(qvel, -10, 10), qpos[0]]``."""
        nq = self.nq
        out[: nq - 1] = data.qpos[1:]
        out[nq - 1 : 2 * nq - 1] = np.clip(data.qvel, -10.0, 10.0)
        out[-1] = data.qpos[0]

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Exponent vectors of the split, train drawn first, then test, from ``rng``.

        ``pearl``: ``n_train + n_test`` vectors ``~ U(-L, L)`` (40 / 10 by default). ``mier-ood``: ``n_train`` (40)
        train vectors ``~ U(-L, L)``, then ``n_test`` (20) shifted ones (:data:`WALKER2D_PARAMS_SPLITS`), so the
        test tasks depend on the train tasks drawn; ``n_train`` must be at least 2.

        Returns:
            ``train`` ``[n_train, n_params]`` and ``test`` ``[n_test, n_params]`` float64 exponents.
        """
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        shift = self.splits[self.split]["test_shift"]
        if shift is None:
            u = self.sample_params(rng, n_tr + n_te)
            return TaskSplit(train=u[:n_tr].copy(), test=u[n_tr:].copy())
        if n_tr < 2:
            raise ValueError(f"split {self.split!r} needs n_train >= 2 (the test tasks use the train std), got {n_tr}")
        train = self.sample_params(rng, n_tr)
        return TaskSplit(train=train, test=self.sample_shifted_params(rng, train, n_te, float(shift)))

    def forward_velocity(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 ``(x' - x) / dt`` from the last observation entry."""
        obs = last_dim(obs, self.obs_dim, "obs").astype(np.float64)
        next_obs = last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
        return (next_obs[..., -1] - obs[..., -1]) / self.dt

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``[...]`` float32 ``v_x + alive_bonus - ctrl_cost_weight ||a||^2`` (the task only shapes the dynamics)."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        r = self.forward_velocity(obs, next_obs) + self.alive_bonus - self.ctrl_cost_weight * np.square(action).sum(-1)
        return np.broadcast_to(r, np.broadcast_shapes(r.shape, tasks.shape[:-1])).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``v_x > success_speed``."""
        tasks = last_dim(tasks, self.task_dim, "tasks")
        ok = self.forward_velocity(obs, next_obs) > self.success_speed
        return np.broadcast_to(ok, np.broadcast_shapes(ok.shape, tasks.shape[:-1])).copy()

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: the robot's health check on the observation (see the subclass)."""
        raise NotImplementedError


class HopperParams(_PlanarParams):
    """PEARL/MIER ``hopper-rand-params`` on Gymnasium's ``hopper.xml`` (gear 200, RK4, ``timestep = 0.002``).

    Task: 16 exponents (4 body masses, 4 y-moments of inertia, 3 joint dampings, 5 sliding frictions incl. the
    floor's).
    Observation (12-D): ``qpos[1:]`` (5), ``clip(qvel, -10, 10)`` (6), torso x. Healthy (rand_param_envs, on the
    observation): finite, ``|qpos[2:]| < 100`` and ``|clip(qvel)| < 100`` (the reference checks the unclipped
    velocities; clipped at 10 that part never fires), height ``qpos[1] > 0.7`` and ``|qpos[2]| < 0.2``.
    See :class:`_PlanarParams` for the reward.
    """

    name: ClassVar[str] = "hopper-params"
    splits: ClassVar[dict[str, dict[str, Any]]] = HOPPER_PARAMS_SPLITS
    xml: ClassVar[str] = "hopper.xml"
    nq: ClassVar[int] = 6
    n_params: ClassVar[int] = 16
    task_dim: int = 16
    obs_dim: int = 12
    action_dim: int = 3

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool, see the class docstring."""
        s = last_dim(next_obs, self.obs_dim, "next_obs")
        return (
            np.isfinite(s).all(-1)
            & (np.abs(s[..., 1:-1]) < 100.0).all(-1)
            & (s[..., 0] > 0.7)
            & (np.abs(s[..., 1]) < 0.2)
        )


class Walker2dParams(_PlanarParams):
    """PEARL/MIER ``walker-rand-params`` on Gymnasium's ``walker2d.xml`` (the gym asset rand_param_envs forked: foot
    frictions 0.9 / 1.9; ``walker2d_v5.xml`` would make both 1.9), gear 100, RK4, ``timestep = 0.002``.

    Task: 28 exponents (7 body masses, 7 y-moments of inertia, 6 joint dampings, 8 sliding frictions incl. the
    floor's).
    Observation (18-D): ``qpos[1:]`` (8), ``clip(qvel, -10, 10)`` (9), torso x. Healthy (rand_param_envs): finite,
    height ``0.8 < qpos[1] < 2`` and ``-1 < qpos[2] < 1``. See :class:`_PlanarParams` for the reward.
    Splits: ``pearl`` (40 / 10) and MIER's out-of-distribution ``mier-ood`` (40 / 20, test dynamics about 5 train
    standard deviations above the train mean; :data:`WALKER2D_PARAMS_SPLITS`).
    """

    name: ClassVar[str] = "walker2d-params"
    splits: ClassVar[dict[str, dict[str, Any]]] = WALKER2D_PARAMS_SPLITS
    xml: ClassVar[str] = "walker2d.xml"
    nq: ClassVar[int] = 9
    n_params: ClassVar[int] = 28
    task_dim: int = 28
    obs_dim: int = 18
    action_dim: int = 6

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool, see the class docstring."""
        s = last_dim(next_obs, self.obs_dim, "next_obs")
        z, ang = s[..., 0], s[..., 1]
        return np.isfinite(s).all(-1) & (z > 0.8) & (z < 2.0) & (ang > -1.0) & (ang < 1.0)


# --------------------------------------------------------------------------------------------- point robot + params

_PR_PARAM_BASES = (1.5, 1.3)  # mass, damping: rand_param_envs' bases of body_mass and dof_damping


class PointRobotParams(HindsightGoalMixin):
    """DRaT's ``Point-Robot-Params``: a 2-D point robot with inertia whose mass and damping vary per task.

    REFERENCE Part B §2.4 leaves the robot open ("a MuJoCo point mass ... or a PEARL point robot with a random
    mass/damping scale on the action"); this is the second reading, in numpy [decision]. State and observation
    ``[x, y, v_x, v_y]``; with mass ``m = 1.5 ** u_m`` and damping ``beta = base_damping * 1.3 ** u_d``:

    ``v' = (1 - beta) v + (max_action / m) clip(a, -1, 1)``, ``p' = p + v'``.

    (``beta = 1, m = 1`` is PEARL's position-controlled robot ``p' = p + 0.1 a``.) Task: ``[g_x, g_y, u_m, u_d]``,
    goals evenly spaced on the upper half-circle of radius ``goal_radius`` and shuffled (as ``point-robot``), or all
    at ``fixed_goal`` (REFERENCE's "dense -distance to a fixed goal" reading). ``u ~ U(-L, L)``, ``L = 1`` by
    default (PR2's limit; with 3 heavy, strongly damped robots cannot reach the goal in 20 steps). Rewards on the new
    position, ``d = ||p' - g||``: ``sparse`` ``1 - d`` if ``d <= success_radius`` else 0 (HTR), ``dense`` ``-d``.
    Starts at rest at the origin; never terminates; horizon 20. No hindsight task; the hindsight goal is the position
    reached, with the task's own mass and damping.
    """

    name: ClassVar[str] = "point-robot-params"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_goal"})
    goal_dim: ClassVar[int] = 2
    obs_dim: int = 4
    action_dim: int = 2
    task_dim: int = 4
    reward_kinds: tuple[str, ...] = ("sparse", "dense")
    default_n_train: int = 80
    default_n_test: int = 20

    def __init__(
        self,
        *,
        goal_radius: float = 1.0,
        success_radius: float = 0.2,
        fixed_goal: tuple[float, float] | None = None,
        base_damping: float = 0.5,
        max_action: float = 0.1,
        log_scale_limit: float = 1.0,
        horizon: int = 20,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius of the goal half-circle (PEARL: 1).
            success_radius: radius of the success disk (and of the sparse reward's support; PEARL: 0.2).
            fixed_goal: if given, every task's goal (only the dynamics vary).
            base_damping: ``beta`` at ``u_d = 0`` (must keep ``beta < 2`` for all tasks: stable).
            max_action: velocity change of a full action at ``m = 1`` (PEARL's displacement: 0.1).
            log_scale_limit: ``L`` of the multipliers.
            horizon: episode length (PEARL: 20).
        """
        self.goal_radius = check_finite(goal_radius, "goal_radius", positive=True)
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.fixed_goal = None if fixed_goal is None else tuple(check_finite(v, "fixed_goal") for v in fixed_goal)
        if self.fixed_goal is not None and len(self.fixed_goal) != 2:
            raise ValueError(f"fixed_goal must be (x, y), got {fixed_goal!r}")
        self.base_damping = check_finite(base_damping, "base_damping", positive=True)
        self.max_action = check_finite(max_action, "max_action", positive=True)
        self.log_scale_limit = check_finite(log_scale_limit, "log_scale_limit", non_negative=True)
        if self.base_damping * _PR_PARAM_BASES[1] ** self.log_scale_limit >= 2.0:
            raise ValueError("base_damping * 1.3 ** log_scale_limit must be < 2 (else the velocity diverges)")
        self.horizon = check_positive_int(horizon, "horizon")

    def mass_damping(self, tasks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``([...], [...])`` float64 mass ``1.5 ** u_m`` and damping ``base_damping * 1.3 ** u_d`` of tasks."""
        tasks = last_dim(tasks, 4, "tasks", np.float64)
        return _PR_PARAM_BASES[0] ** tasks[..., 2], self.base_damping * _PR_PARAM_BASES[1] ** tasks[..., 3]

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Goals (``linspace(0, pi, n)`` on the half-circle, shuffled; or ``fixed_goal``), exponents ``U(-L, L)``."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        n = n_tr + n_te
        if self.fixed_goal is None:
            a = np.linspace(0.0, np.pi, n)[rng.permutation(n)]
            goals = self.goal_radius * np.stack([np.cos(a), np.sin(a)], axis=-1)
        else:
            goals = np.tile(np.asarray(self.fixed_goal, dtype=np.float64), (n, 1))
        u = rng.uniform(-self.log_scale_limit, self.log_scale_limit, size=(n, 2))
        tasks = np.concatenate([goals, u], axis=1)
        return TaskSplit(train=tasks[:n_tr].copy(), test=tasks[n_tr:].copy())

    def achieved_goal(self, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64: the position reached, ``p'`` (the hindsight goal; mass and damping stay the task's)."""
        return last_dim(next_obs, 4, "next_obs", np.float64)[..., :2]

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 ``||p' - g||``."""
        tasks = last_dim(tasks, 4, "tasks", np.float64)
        next_obs = last_dim(next_obs, 4, "next_obs", np.float64)
        return np.linalg.norm(next_obs[..., :2] - tasks[..., :2], axis=-1)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``[...]`` float32, see the class docstring (``obs`` and ``action`` are unused)."""
        return goal_reward(self, kind, self.distance, tasks, next_obs).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``d <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Not defined: the task's dynamics parameters cannot be read off a transition."""
        raise NotImplementedError(DYNAMICS_NO_HINDSIGHT)

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: never (the robot cannot fail; episodes end at the horizon)."""
        return never_terminates(tasks, next_obs, self.task_dim)

    def make_env(self, n: int) -> PointRobotParamsEnv:
        """A batched environment of ``n`` parallel episodes."""
        return PointRobotParamsEnv(self, n)


@dataclass(frozen=True)
class PointRobotParamsState:
    """Snapshot of a :class:`PointRobotParamsEnv`: ``state`` ``[n, 4]`` float32, ``tasks`` ``[n, 4]``, ``t``."""

    state: np.ndarray
    tasks: np.ndarray
    t: int


class PointRobotParamsEnv(BatchedEnv):
    """``n`` :class:`PointRobotParams` episodes stepped together with numpy (float32 state)."""

    def __init__(self, family: PointRobotParams, n: int) -> None:
        """Build ``n`` episodes; call :meth:`reset` before stepping.

        Args:
            family: the task family.
            n: number of parallel episodes (``>= 1``).
        """
        self.family = family
        self.n = check_positive_int(n, "n")
        self._tasks: np.ndarray | None = None
        self._state = np.zeros((self.n, 4), dtype=np.float32)
        self._gain = np.zeros((self.n, 1), dtype=np.float32)
        self._keep = np.zeros((self.n, 1), dtype=np.float32)
        self._t = 0

    @property
    def t(self) -> int:
        """Number of steps taken since the last :meth:`reset`."""
        return self._t

    def _bind(self, tasks: np.ndarray) -> np.ndarray:
        tasks = np.asarray(tasks, dtype=np.float64)
        if tasks.shape != (self.n, 4):
            raise ValueError(f"tasks must have shape ({self.n}, 4), got {tasks.shape}")
        if not np.isfinite(tasks).all():
            raise ValueError("tasks contain non-finite values")
        m, beta = self.family.mass_damping(tasks)
        self._gain = (self.family.max_action / m).astype(np.float32)[:, None]
        self._keep = (1.0 - beta).astype(np.float32)[:, None]
        self._tasks = tasks.copy()
        return tasks

    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start ``n`` episodes at rest at the origin; returns ``[n, 4]`` float32 observations."""
        self._bind(tasks)
        self._state = np.zeros((self.n, 4), dtype=np.float32)
        self._t = 0
        return self._state.copy()

    def step(self, action: np.ndarray) -> StepResult:
        """Advance every robot by one step (see :class:`PointRobotParams`)."""
        if self._tasks is None:
            raise RuntimeError("PointRobotParamsEnv.step called before reset()")
        fam = self.family
        if self._t >= fam.horizon:
            raise RuntimeError(f"episodes were truncated at the horizon ({fam.horizon} steps); call reset() first")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.n, 2):
            raise ValueError(f"action must have shape ({self.n}, 2), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains non-finite values")
        action = np.clip(action, -1.0, 1.0)
        obs = self._state
        v = self._keep * obs[:, 2:] + self._gain * action
        next_obs = np.concatenate([obs[:, :2] + v, v], axis=1).astype(np.float32)
        rewards = {kind: fam.reward(self._tasks, obs, action, next_obs, kind) for kind in fam.reward_kinds}
        success = fam.success(self._tasks, obs, action, next_obs)
        self._state = next_obs
        self._t += 1
        return StepResult(
            next_obs=next_obs.copy(),
            rewards=rewards,
            terminated=np.zeros(self.n, dtype=bool),
            truncated=np.full(self.n, self._t >= fam.horizon, dtype=bool),
            success=success,
        )

    def get_state(self) -> PointRobotParamsState:
        """Exact snapshot (see :class:`PointRobotParamsState`)."""
        if self._tasks is None:
            raise RuntimeError("PointRobotParamsEnv.get_state called before reset()")
        return PointRobotParamsState(state=self._state.copy(), tasks=self._tasks.copy(), t=self._t)

    def set_state(self, state: PointRobotParamsState) -> np.ndarray:
        """Restore a :meth:`get_state` snapshot; returns the ``[n, 4]`` float32 observations."""
        self._bind(state.tasks)
        s = np.asarray(state.state, dtype=np.float32)
        if s.shape != (self.n, 4):
            raise ValueError(f"state.state must have shape ({self.n}, 4), got {s.shape}")
        self._state = s.copy()
        self._t = int(state.t)
        return self._state.copy()


__all__ = [
    "HOPPER_PARAMS_SPLITS",
    "WALKER2D_PARAMS_SPLITS",
    "HopperParams",
    "PointRobotParams",
    "PointRobotParamsEnv",
    "PointRobotParamsState",
    "Walker2dParams",
]
