"""Ant task families: direction (PEARL ``ant-dir``, MIER's OOD split), goal in a disk (PEARL ``ant-goal``), goal on
a semicircle (MAESN/HTR, dense and sparse), DRaT's goal on a semicircle under randomised dynamics, and MIER's negated
joints. All run on Gymnasium's ``ant.xml`` (gear 150, RK4, ``timestep = 0.01``) with ``frame_skip=5``
(``dt = 0.05`` s).

**Observation** (113-D, oyster ``ant-goal``): ``qpos`` (15: torso xyz, torso quaternion, 8 joint angles), ``qvel``
(14), then ``clip(cfrc_ext, -1, 1)`` of all 14 bodies (84, world body included). Every ant family uses this one
observation so that each reward (torso xy for goals and velocities, the contact cost) is a pure function of
``(obs, action, next_obs)``; oyster's ``ant-dir`` and MIER's ant used the 27-D ``qpos[2:], qvel`` instead and read
positions and contact forces from the simulator (see ``docs/envs.md``).

**Action**: 8 joint torques, normalised ``[-1, 1]`` = the model's ``ctrlrange``.

**Initial state**: ``qpos0 + U(-0.1, 0.1)``, ``qvel = 0.1 N(0, 1)``. Horizon 200.

**Health** (oyster/MIER/Gymnasium): the state is finite and the torso height ``z = obs[2]`` is in ``[0.2, 1.0]``.
Families with ``terminate_when_unhealthy`` end the episode (``terminated``) on the first unhealthy state.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.helpers import (
    along_direction,
    check_bool,
    check_finite,
    check_fraction,
    check_positive_int,
    goal_reward,
    last_dim,
    task_count,
    wrap_angle,
)
from metarelabel.envs.mixins import (
    HindsightGoalMixin,
    NegatedJointsMixin,
    RandParamsMixin,
    SustainedSuccessMixin,
    negated_joint_masks,
)
from metarelabel.envs.mujoco_base import HealthyTerminationMixin, MujocoFamily

if TYPE_CHECKING:
    import mujoco

_NQ, _NV = 15, 14
_CFRC = slice(_NQ + _NV, None)


class _AntFamily(HealthyTerminationMixin, MujocoFamily):
    """Shared Ant model, observation, velocity, contact cost and health check."""

    xml: ClassVar[str] = "ant.xml"
    frame_skip: ClassVar[int] = 5
    timestep: ClassVar[float] = 0.01
    uses_contact_forces: ClassVar[bool] = True
    obs_dim: int = 113
    action_dim: int = 8
    healthy_z_index = 2  # torso z in qpos
    healthy_z_range: tuple[float, float] = (0.2, 1.0)
    contact_cost_weight: float = 0.5e-3
    terminate_when_unhealthy: bool = False

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[qpos, qvel, clip(cfrc_ext, -1, 1)]`` (113,)."""
        out[:_NQ] = data.qpos
        out[_NQ : _NQ + _NV] = data.qvel
        out[_CFRC] = np.clip(data.cfrc_ext, -1.0, 1.0).ravel()

    def torso_xy(self, obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 torso position in the plane (``qpos[:2]``)."""
        return last_dim(obs, self.obs_dim, "obs")[..., :2].astype(np.float64)

    def torso_velocity(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 planar torso velocity ``(xy' - xy) / dt`` (oyster's finite difference)."""
        return (self.torso_xy(next_obs) - self.torso_xy(obs)) / self.dt

    def contact_cost(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 ``contact_cost_weight * ||clip(cfrc_ext', -1, 1)||^2``."""
        next_obs = last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
        return self.contact_cost_weight * np.square(next_obs[..., _CFRC]).sum(-1)

    @staticmethod
    def _sq(action: np.ndarray) -> np.ndarray:
        return np.square(np.asarray(action, dtype=np.float64)).sum(-1)


# --------------------------------------------------------------------------------------------- direction

ANT_DIR_SPLITS: dict[str, dict[str, Any]] = {
    "pearl": {"n_train": 2, "n_test": 2},
    "mier-ood": {"n_train": 100, "n_test": 10},
}
"""``pearl``: forward/backward, ``{0, pi}``, both used for train and test (oyster ``ant-dir``). ``mier-ood``: MIER's
OOD ant-dir, train angles ~ U(0, 1.5 pi), test ``linspace(1.5 pi, 2 pi, n_test)``."""


class AntDir(SustainedSuccessMixin, _AntFamily):
    """Run in a direction ``theta`` (PEARL ``ant-dir``; MIER's OOD split via ``split``).

    Task: ``[theta]``. With ``v`` the planar torso velocity and ``u = (cos theta, sin theta)``, reward (``dense``,
    oyster): ``v . u - 0.5 ||a||^2 - contact_cost + 1`` (survive bonus). Terminates when unhealthy (oyster).
    Success of a step: ``v . u > success_speed`` (0.5 m/s) and the angle between ``v`` and ``u`` at most
    ``angle_tol`` (45 degrees); of an episode: on at least ``success_fraction`` of the second half's steps, so the
    ant kept running that way and did not fall (steps after a termination count as failed). Hindsight task: the
    direction moved in, ``atan2(v_y, v_x)`` in ``[0, 2 pi)``; it is a success of the transition where the torso
    moved faster than ``success_speed``.
    """

    name: ClassVar[str] = "ant-dir"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    task_dim: int = 1
    reward_kinds: tuple[str, ...] = ("dense",)

    def __init__(
        self,
        *,
        split: str = "pearl",
        ctrl_cost_weight: float = 0.5,
        survive_reward: float = 1.0,
        terminate_when_unhealthy: bool = True,
        success_speed: float = 0.5,
        angle_tol: float = math.pi / 4,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            split: ``pearl`` or ``mier-ood`` (see :data:`ANT_DIR_SPLITS`).
            ctrl_cost_weight: weight of ``||a||^2`` (oyster: 0.5).
            survive_reward: per-step bonus (oyster: 1.0).
            terminate_when_unhealthy: end episodes on an unhealthy state (oyster: True).
            success_speed: speed (m/s) along the direction above which a step can count as a success (0.5: the
                torso's per-step speed swings by about 0.4 m/s with the gait; a 1 m/s gait stays above it).
            angle_tol: largest angle (radians) between the motion and the direction for a success (45 degrees:
                the torso's per-step heading wobbles by about 15 degrees at 1 m/s).
            success_fraction: least share of the second half's steps that must succeed for an episode to succeed.
            horizon: episode length (PEARL: 200).
        """
        if split not in ANT_DIR_SPLITS:
            raise ValueError(f"unknown split {split!r} for ant-dir; allowed: {', '.join(ANT_DIR_SPLITS)}")
        self.split = split
        self.default_n_train = ANT_DIR_SPLITS[split]["n_train"]
        self.default_n_test = ANT_DIR_SPLITS[split]["n_test"]
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.survive_reward = check_finite(survive_reward, "survive_reward")
        self.terminate_when_unhealthy = check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.success_speed = check_finite(success_speed, "success_speed", non_negative=True)
        self.angle_tol = check_finite(angle_tol, "angle_tol", positive=True)
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Directions of the split; ``pearl`` has exactly the 2 tasks ``{0, pi}`` for both train and test."""
        if self.split == "pearl":
            for value, what in ((n_train, "n_train"), (n_test, "n_test")):
                if value is not None and value != 2:
                    raise ValueError(f"ant-dir split 'pearl' has exactly 2 tasks; {what} must be 2, got {value}")
            tasks = np.array([[0.0], [np.pi]])
            return TaskSplit(train=tasks.copy(), test=tasks.copy())
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        train = rng.uniform(0.0, 1.5 * np.pi, size=n_tr)
        test = np.linspace(1.5 * np.pi, 2.0 * np.pi, n_te) if n_te > 1 else np.array([1.5 * np.pi])
        return TaskSplit(train=train[:, None], test=test[:, None].astype(np.float64))

    def _along(self, tasks: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tasks = last_dim(tasks, 1, "tasks").astype(np.float64)
        return along_direction(tasks[..., 0], self.torso_velocity(obs, next_obs))

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        along, _ = self._along(tasks, obs, next_obs)
        r = along - self.ctrl_cost_weight * self._sq(action) - self.contact_cost(next_obs) + self.survive_reward
        return r.astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: moving along the direction faster than ``success_speed``, within ``angle_tol``."""
        along, speed = self._along(tasks, obs, next_obs)
        return (along > self.success_speed) & (along >= speed * math.cos(self.angle_tol))

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 1]`` float64 direction of the torso's motion in ``[0, 2 pi)``."""
        v = self.torso_velocity(obs, next_obs)
        return wrap_angle(np.arctan2(v[..., 1], v[..., 0]))[..., None]


# --------------------------------------------------------------------------------------------- goals


class _AntGoalBase(_AntFamily):
    """Goal ``g`` in the plane; the torso xy ``p'`` after the step is what is reached."""

    task_dim: int = 2
    success_radius: float
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 Euclidean distance of the torso to the goal after the step."""
        tasks = last_dim(tasks, 2, "tasks").astype(np.float64)
        return np.linalg.norm(self.torso_xy(next_obs) - tasks, axis=-1)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``||p' - g|| <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64: the torso position reached, ``p'``."""
        return self.torso_xy(next_obs)


class AntGoal(_AntGoalBase):
    """Reach a goal in a disk of radius 3 (PEARL ``ant-goal``, task structure of ProMP's ``AntRandGoal``).

    Task: ``[g_x, g_y]``, angle ~ U(0, 2 pi), radius ``3 sqrt(U)`` (uniform in the disk). Reward (``dense``, oyster):
    ``-||p' - g||_1 - 0.1 ||a||^2 - contact_cost`` (no survive bonus). Never terminates (oyster). Success:
    ``||p' - g||_2 <= success_radius``. Hindsight task: ``p'``.
    """

    name: ClassVar[str] = "ant-goal"
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 150
    default_n_test: int = 30

    def __init__(
        self,
        *,
        goal_radius: float = 3.0,
        ctrl_cost_weight: float = 0.1,
        success_radius: float = 0.5,
        terminate_when_unhealthy: bool = False,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius of the goal disk (oyster: 3).
            ctrl_cost_weight: weight of ``||a||^2`` (oyster: 0.1).
            success_radius: Euclidean distance to the goal that counts as reached.
            terminate_when_unhealthy: end episodes on an unhealthy state (oyster: False).
            horizon: episode length (PEARL: 200).
        """
        self.goal_radius = check_finite(goal_radius, "goal_radius", positive=True)
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.terminate_when_unhealthy = check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.horizon = check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` goals uniform in the disk (angle first, then radius, as oyster), train first."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        n = n_tr + n_te
        a = rng.uniform(0.0, 2.0 * np.pi, size=n)
        r = self.goal_radius * np.sqrt(rng.uniform(0.0, 1.0, size=n))
        goals = np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)
        return TaskSplit(train=goals[:n_tr].copy(), test=goals[n_tr:].copy())

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        l1 = np.abs(self.torso_xy(next_obs) - tasks).sum(-1)
        return (-l1 - self.ctrl_cost_weight * self._sq(action) - self.contact_cost(next_obs)).astype(np.float32)


class AntGoalSemicircle(_AntGoalBase):
    """Reach a goal on the upper semicircle of radius 2 (MAESN's ant, as used by HTR, with HTR's sparse reward).

    Task: ``[g_x, g_y] = 2 (cos phi, sin phi)``, ``phi ~ U(0, pi)``. With ``d = ||p' - g||_2`` and the usual terms
    ``extra = -ctrl_cost_weight ||a||^2 - contact_cost + survive_reward``:

    * ``dense``: ``-d + extra`` (HTR: "negative distance to the goal");
    * ``sparse`` (HTR's thresholded goal reward, rescaled positive as its point robot): ``1 - d`` if
      ``d <= success_radius`` else ``0``, plus ``extra``.

    Success: ``d <= success_radius`` (0.8, MAESN's goal region). Hindsight task: ``p'``. Never terminates by
    default (oyster-based HTR); ``terminate_when_unhealthy=True`` gives MAESN's termination.
    """

    name: ClassVar[str] = "ant-goal-semicircle"
    reward_kinds: tuple[str, ...] = ("dense", "sparse")
    default_n_train: int = 100
    default_n_test: int = 30

    def __init__(
        self,
        *,
        goal_radius: float = 2.0,
        success_radius: float = 0.8,
        ctrl_cost_weight: float = 0.1,
        survive_reward: float = 0.05,
        terminate_when_unhealthy: bool = False,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius of the goal semicircle (MAESN/HTR/HFR: 2).
            success_radius: radius of the sparse-reward region around the goal (MAESN: 0.8).
            ctrl_cost_weight: weight of ``||a||^2`` (oyster's ant-goal value for this gear-150 ant; MAESN's 0.005
                on the gear-30 rllab ant is 0.125 in torque units).
            survive_reward: per-step bonus (MAESN: 0.05).
            terminate_when_unhealthy: end episodes on an unhealthy state (MAESN: True; oyster port: False).
            horizon: episode length (200).
        """
        self.goal_radius = check_finite(goal_radius, "goal_radius", positive=True)
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.survive_reward = check_finite(survive_reward, "survive_reward")
        self.terminate_when_unhealthy = check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.horizon = check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` goals at angles ~ U(0, pi) on the semicircle, train first."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        phi = rng.uniform(0.0, np.pi, size=n_tr + n_te)
        goals = self.goal_radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        return TaskSplit(train=goals[:n_tr].copy(), test=goals[n_tr:].copy())

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        goal = goal_reward(self, kind, self.distance, tasks, next_obs)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        extra = -self.ctrl_cost_weight * self._sq(action) - self.contact_cost(next_obs) + self.survive_reward
        return (goal + extra).astype(np.float32)


# --------------------------------------------------------------------------------------------- goal + params


class AntGoalParamsSparse(HindsightGoalMixin, RandParamsMixin, AntGoalSemicircle):
    """DRaT's ``Ant-Goal-Params-Sparse``: :class:`AntGoalSemicircle` (goal at radius 2 on the upper semicircle, HTR's
    sparse reward ``1 - d`` inside ``success_radius`` plus control, contact and survive terms) under randomised
    dynamics (:class:`~metarelabel.envs.mixins.RandParamsMixin`).

    Task: ``[g_x, g_y, u...]`` with 70 exponents (13 body masses, 39 inertia elements, 8 joint dampings, 10 sliding
    frictions: the floor's, the torso's and the 8 leg segments'; the four ``aux_*_geom`` hip capsules lie inside the
    torso sphere and never touch the floor, so their friction is not randomised), ``u ~ U(-L, L)``.
    ``log_scale_limit`` defaults to 1 [decision]: DRaT gives none; 1 is rand_param_envs' default (its PR2), milder
    than Hopper/Walker's 3 so that the sparse goal stays reachable (not measured). Rewards
    ``sparse`` (the family's) and ``dense`` (``-d`` plus the same terms) on the goal part. No hindsight task; the
    hindsight goal is the torso position reached, with the task's own dynamics.
    """

    name: ClassVar[str] = "ant-goal-params-sparse"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_goal"})
    goal_dim: ClassVar[int] = 2
    n_params: ClassVar[int] = 70
    param_offset: ClassVar[int] = 2
    frictionless_geoms: ClassVar[tuple[str, ...]] = ("aux_1_geom", "aux_2_geom", "aux_3_geom", "aux_4_geom")
    task_dim: int = 2 + 70
    reward_kinds: tuple[str, ...] = ("sparse", "dense")

    def __init__(self, *, log_scale_limit: float = 1.0, **params: Any) -> None:
        """Build the family.

        Args:
            log_scale_limit: ``L`` of the multipliers ``base ** U(-L, L)`` (default 1, see the class docstring).
            **params: :class:`AntGoalSemicircle` parameters (``goal_radius``, ``success_radius``,
                ``ctrl_cost_weight``, ``survive_reward``, ``terminate_when_unhealthy``, ``horizon``).
        """
        super().__init__(**params)
        self.log_scale_limit = check_finite(log_scale_limit, "log_scale_limit", non_negative=True)

    def achieved_goal(self, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64: the torso position reached (the hindsight goal; the dynamics stay the task's)."""
        return self.torso_xy(next_obs)

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 distance of the torso to the task's goal (``tasks[..., :2]``) after the step."""
        tasks = last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return np.linalg.norm(self.torso_xy(next_obs) - tasks[..., :2], axis=-1)

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Semicircle goals (as ``ant-goal-semicircle``, 100 / 30), then exponents ``~ U(-L, L)``, train first."""
        goals = super().sample_tasks(rng, n_train, n_test)
        n_tr, n_te = len(goals.train), len(goals.test)
        u = self.sample_params(rng, n_tr + n_te)
        return TaskSplit(
            train=np.concatenate([goals.train, u[:n_tr]], axis=1), test=np.concatenate([goals.test, u[n_tr:]], axis=1)
        )


# --------------------------------------------------------------------------------------------- negated joints


class AntNegatedJoints(SustainedSuccessMixin, NegatedJointsMixin, _AntFamily):
    """MIER's ``ant-negated-joints``: run forward (+x) with some joints' controls negated.

    Task: a sign mask ``m`` over the 8 actuators (Gymnasium order hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2,
    hip_3, ankle_3); the simulator receives ``m * a``. Train: 4 of joints 0-6 negated (C(7, 4) = 35 tasks); test:
    joint 7 plus 3 of joints 0-6, the first 15 of C(7, 3) (MIER's code asserts 50 tasks = 35 + 15; its config's
    35 validation tasks cannot be built). Reward (``dense``, MIER): ``v_x - 0.5 ||a||^2 - contact_cost + 1``.
    Terminates when unhealthy (MIER). Success of a step: ``v_x > success_speed`` (0.5 m/s); of an episode: on at
    least ``success_fraction`` of the second half's steps (steps after a termination count as failed). No hindsight
    task.
    """

    name: ClassVar[str] = "ant-negated-joints"
    task_dim: int = 8
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 35
    default_n_test: int = 15

    def __init__(
        self,
        *,
        ctrl_cost_weight: float = 0.5,
        survive_reward: float = 1.0,
        terminate_when_unhealthy: bool = True,
        success_speed: float = 0.5,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            ctrl_cost_weight: weight of ``||a||^2`` (MIER: 0.5).
            survive_reward: per-step bonus (MIER: 1.0).
            terminate_when_unhealthy: end episodes on an unhealthy state (MIER: True).
            success_speed: forward speed (m/s) above which a step counts as a success (as ``ant-dir``).
            success_fraction: least share of the second half's steps that must succeed for an episode to succeed.
            horizon: episode length (200).
        """
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.survive_reward = check_finite(survive_reward, "survive_reward")
        self.terminate_when_unhealthy = check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.success_speed = check_finite(success_speed, "success_speed")
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")
        self.train_masks, self.test_masks = negated_joint_masks(8, 4, 3, n_test=15)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32 (the mask does not change ``||a||^2``)."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        vx = self.torso_velocity(obs, next_obs)[..., 0]
        r = vx - self.ctrl_cost_weight * self._sq(action) - self.contact_cost(next_obs) + self.survive_reward
        return np.broadcast_to(r, np.broadcast_shapes(r.shape, tasks.shape[:-1])).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``v_x > success_speed``."""
        tasks = last_dim(tasks, self.task_dim, "tasks")
        ok = self.torso_velocity(obs, next_obs)[..., 0] > self.success_speed
        return np.broadcast_to(ok, np.broadcast_shapes(ok.shape, tasks.shape[:-1])).copy()


__all__ = ["ANT_DIR_SPLITS", "AntDir", "AntGoal", "AntGoalParamsSparse", "AntGoalSemicircle", "AntNegatedJoints"]
