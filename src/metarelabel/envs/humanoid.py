"""Humanoid families on Gymnasium's ``humanoid.xml`` (PGS solver, RK4, ``timestep = 0.003``) with ``frame_skip=5``
(``dt = 0.015`` s): Humanoid-Dir (PEARL/MIER ``humanoid-dir``) and, built on it, DRaT's
``humanoid-goal-params-sparse`` (goals on a semicircle under randomised dynamics).

**Observation** (378-D): oyster/gym-v2's 376 dims, ``qpos[2:]`` (22), ``qvel`` (23), ``cinert`` (14 x 10),
``cvel`` (14 x 6), ``qfrc_actuator`` (23), ``cfrc_ext`` (14 x 6), all bodies incl. the world, then the planar
centre of mass ``com_xy`` (2), which the reward needs and the reference read from the simulator.

**Action**: 17 joint torques, normalised ``[-1, 1]`` = ``ctrlrange`` ``[-0.4, 0.4]`` (so ``ctrl = 0.4 a``).

**Initial state**: ``qpos0 + U(-0.01, 0.01)``, ``qvel = U(-0.01, 0.01)``. Horizon 200.

**Health**: the torso height ``qpos[2] = obs[0]`` in ``[1, 2]`` and a finite observation; both families terminate on
the first unhealthy state by default.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

from metarelabel.envs.base import TaskFamily, TaskSplit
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
from metarelabel.envs.mixins import HindsightGoalMixin, RandParamsMixin, SustainedSuccessMixin
from metarelabel.envs.mujoco_base import HealthyTerminationMixin, MujocoFamily

if TYPE_CHECKING:
    import mujoco

_CFRC = slice(292, 376)
_COM = slice(376, 378)
CTRL_SCALE = 0.4
"""Half-width of the humanoid's ``ctrlrange`` (``ctrl = CTRL_SCALE * a``)."""


class HumanoidDir(SustainedSuccessMixin, HealthyTerminationMixin, MujocoFamily):
    """Run in a direction ``theta`` (PEARL/MIER ``humanoid-dir``).

    Task: ``[theta]``, ~ U(0, 2 pi). With ``c`` the centre of mass, ``u = (cos theta, sin theta)`` and
    ``ctrl = 0.4 a``, reward (``dense``, oyster/MIER): ``0.25 u . (c' - c) / timestep - 0.1 ||ctrl||^2
    - min(5e-7 ||cfrc_ext'||^2, 10) + 5``. The velocity term divides by the physics ``timestep`` (0.003 s), not
    ``dt``: it is ``1.25`` times the velocity along ``u`` (Gymnasium v5's ``forward_reward_weight``).
    Terminates when the torso height ``qpos[2] = obs[0]`` leaves ``[1, 2]`` (or the state is not finite).
    Success of a step: the centre of mass moves along ``u`` faster than ``success_speed`` (0.3 m/s), within
    ``angle_tol`` (30 degrees) of ``u``; of an episode: on at least ``success_fraction`` of the second half's steps, so
    the humanoid walked that way and did not fall (steps after a termination count as failed). Hindsight task: the
    direction of the centre of mass's motion, in ``[0, 2 pi)``; it is a success of the transition where the centre
    of mass moved faster than ``success_speed``.
    """

    healthy_z_index = 0  # torso height qpos[2] (oyster drops the root xy from the observation)

    name: ClassVar[str] = "humanoid-dir"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    xml: ClassVar[str] = "humanoid.xml"
    frame_skip: ClassVar[int] = 5
    timestep: ClassVar[float] = 0.003
    reset_noise_qpos: ClassVar[float] = 0.01
    reset_noise_qvel: ClassVar[float] = 0.01
    qvel_noise: ClassVar[Literal["normal", "uniform"]] = "uniform"
    uses_contact_forces: ClassVar[bool] = True
    obs_dim: int = 378
    action_dim: int = 17
    task_dim: int = 1
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 100
    default_n_test: int = 30

    def __init__(
        self,
        *,
        lin_vel_factor: float = 0.25,
        ctrl_cost_weight: float = 0.1,
        impact_cost_weight: float = 0.5e-6,
        impact_cost_max: float = 10.0,
        alive_bonus: float = 5.0,
        healthy_z_range: tuple[float, float] = (1.0, 2.0),
        terminate_when_unhealthy: bool = True,
        success_speed: float = 0.3,
        angle_tol: float = math.pi / 6,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            lin_vel_factor: weight of the displacement / timestep term (oyster/MIER: 0.25).
            ctrl_cost_weight: weight of ``||ctrl||^2`` in physical units (0.1).
            impact_cost_weight: weight of ``||cfrc_ext||^2`` (0.5e-6).
            impact_cost_max: cap of the impact cost (10).
            alive_bonus: per-step bonus (5).
            healthy_z_range: torso heights that are healthy (``(1, 2)``).
            terminate_when_unhealthy: end episodes on an unhealthy state (oyster: True).
            success_speed: speed along the direction (m/s) above which a step can count as a success (0.3: a slow
                walk; standing, swaying or falling over does not keep it up).
            angle_tol: largest angle (radians) between the motion and the direction for a success.
            success_fraction: least share of the second half's steps that must succeed for an episode to succeed.
            horizon: episode length (PEARL: 200).
        """
        self.lin_vel_factor = check_finite(lin_vel_factor, "lin_vel_factor")
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.impact_cost_weight = check_finite(impact_cost_weight, "impact_cost_weight", non_negative=True)
        self.impact_cost_max = check_finite(impact_cost_max, "impact_cost_max", non_negative=True)
        self.alive_bonus = check_finite(alive_bonus, "alive_bonus")
        lo, hi = (check_finite(v, "healthy_z_range") for v in healthy_z_range)
        if not lo < hi:
            raise ValueError(f"healthy_z_range must be (low, high) with low < high, got {healthy_z_range!r}")
        self.healthy_z_range = (lo, hi)
        self.terminate_when_unhealthy = check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.success_speed = check_finite(success_speed, "success_speed", non_negative=True)
        self.angle_tol = check_finite(angle_tol, "angle_tol", positive=True)
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")

    # -------------------------------------------------------------- simulator

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[qpos[2:], qvel, cinert, cvel, qfrc_actuator, cfrc_ext, com_xy]`` (378,)."""
        out[0:22] = data.qpos[2:]
        out[22:45] = data.qvel
        out[45:185] = data.cinert.ravel()
        out[185:269] = data.cvel.ravel()
        out[269:292] = data.qfrc_actuator
        out[_CFRC] = data.cfrc_ext.ravel()
        mass = model.body_mass
        out[_COM] = (mass @ data.xipos)[:2] / mass.sum()

    # ------------------------------------------------------------------ tasks

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` directions ~ U(0, 2 pi), train first (oyster/MIER draw them unseeded)."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        d = rng.uniform(0.0, 2.0 * np.pi, size=n_tr + n_te)[:, None]
        return TaskSplit(train=d[:n_tr].copy(), test=d[n_tr:].copy())

    # ---------------------------------------------------------------- rewards

    def com_velocity(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 planar centre-of-mass velocity ``(c' - c) / dt``."""
        obs = last_dim(obs, self.obs_dim, "obs").astype(np.float64)
        next_obs = last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
        return (next_obs[..., _COM] - obs[..., _COM]) / self.dt

    def _along(self, tasks: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tasks = last_dim(tasks, 1, "tasks").astype(np.float64)
        return along_direction(tasks[..., 0], self.com_velocity(obs, next_obs))

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        along, _ = self._along(tasks, obs, next_obs)
        lin_vel = self.lin_vel_factor * along * self.dt / self.timestep
        ctrl = self.ctrl_cost_weight * np.square(CTRL_SCALE * action).sum(-1)
        impact = np.minimum(self.impact_cost_weight * np.square(next_obs[..., _CFRC]).sum(-1), self.impact_cost_max)
        return (lin_vel - ctrl - impact + self.alive_bonus).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: moving along the direction faster than ``success_speed``, within ``angle_tol``."""
        along, speed = self._along(tasks, obs, next_obs)
        return (along > self.success_speed) & (along >= speed * math.cos(self.angle_tol))

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 1]`` float64 direction of the centre of mass's motion in ``[0, 2 pi)``."""
        v = self.com_velocity(obs, next_obs)
        return wrap_angle(np.arctan2(v[..., 1], v[..., 0]))[..., None]


# --------------------------------------------------------------------------------------------- goal + params


class HumanoidGoalParamsSparse(HindsightGoalMixin, RandParamsMixin, HumanoidDir):
    """DRaT's ``Humanoid-Goal-Params-Sparse``: the humanoid walks to a goal on the upper semicircle under randomised
    dynamics (REFERENCE Part B §2.4: "goals on a semicircle"; the sparse structure of the ant's, "with radius and
    threshold to be tuned so that random exploration rarely succeeds").

    Built on :class:`HumanoidDir` (Gymnasium's ``humanoid.xml``, ``dt = 0.015`` s, the 378-D observation whose last
    two entries are the planar centre of mass ``c``, health check torso height in ``[1, 2]``, termination when
    unhealthy) and :class:`~metarelabel.envs.mixins.RandParamsMixin` (rand_param_envs
    multipliers). What DRaT leaves open, all [decision]:

    * **Goal**: ``goal_radius (cos phi, sin phi)``, ``phi ~ U(0, pi)``, ``goal_radius = 1.5``, ``success_radius =
      0.5``; the centre of mass is what reaches it. Under uniform random actions the humanoid falls and the episode
      terminates after about 25 steps with the centre of mass 0.06 m from the start on average and 0.2 m at most (32
      episodes, measured; even without termination, flailing on the floor for 200 steps, at most 1.07 m and no
      success), so random exploration never gets within 0.5 of a goal (1 m of travel needed), while a walking
      policy needs only about 0.35 m/s to get there within the 200-step (3 s) horizon.
    * **Reward** with ``d = ||c' - g||``: goal term ``sparse`` ``1 - d / r`` if ``d <= r`` else 0 (``r =
      success_radius``), ``dense`` ``-d``; plus the humanoid's terms ``-0.1 ||ctrl||^2 - min(5e-7 ||cfrc_ext'||^2, 10)
      + 5`` (alive bonus), as ``humanoid-dir`` without its velocity term. Success of a step ``d <= r``; of an
      episode, some step reached the goal (the goal-reaching papers' definition, not ``humanoid-dir``'s sustained
      one).
    * **Dynamics**: ``body_mass`` (13 bodies), ``body_inertia`` (all 39 principal moments: the free root turns every
      body about every axis) and ``dof_damping`` (the 17 hinge dofs), ``u ~ U(-L, L)`` with ``L = 1`` (as
      ``ant-goal-params-sparse``). ``geom_friction`` is **not** randomised: the humanoid's geoms have the floor's
      sliding friction 1 and MuJoCo takes the larger of the two geoms' coefficients, so a multiplier below 1 would
      have no effect. Task ``[g_x, g_y, u (69)]``.
    * 100 train / 30 test tasks (as ``humanoid-dir`` and ``ant-goal-params-sparse``). No hindsight task (the task
      includes dynamics); the hindsight goal is the centre of mass reached, with the task's own dynamics.
    """

    name: ClassVar[str] = "humanoid-goal-params-sparse"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_goal"})
    goal_dim: ClassVar[int] = 2
    rand_fields: ClassVar[tuple[str, ...]] = ("body_mass", "body_inertia", "dof_damping")
    n_params: ClassVar[int] = 69
    param_offset: ClassVar[int] = 2
    task_dim: int = 2 + 69
    reward_kinds: tuple[str, ...] = ("sparse", "dense")
    default_n_train: int = 100
    default_n_test: int = 30

    def __init__(
        self,
        *,
        goal_radius: float = 1.5,
        success_radius: float = 0.5,
        log_scale_limit: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        impact_cost_weight: float = 0.5e-6,
        impact_cost_max: float = 10.0,
        alive_bonus: float = 5.0,
        healthy_z_range: tuple[float, float] = (1.0, 2.0),
        terminate_when_unhealthy: bool = True,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius of the goal semicircle (1.5, see the class docstring).
            success_radius: radius of the success / sparse-reward region around the goal (0.5).
            log_scale_limit: ``L`` of the multipliers ``base ** U(-L, L)`` (1).
            ctrl_cost_weight: weight of ``||ctrl||^2`` in physical units (0.1).
            impact_cost_weight: weight of ``||cfrc_ext||^2`` (0.5e-6).
            impact_cost_max: cap of the impact cost (10).
            alive_bonus: per-step bonus (5).
            healthy_z_range: torso heights that are healthy (``(1, 2)``).
            terminate_when_unhealthy: end episodes on an unhealthy state (True).
            horizon: episode length (200).
        """
        super().__init__(
            ctrl_cost_weight=ctrl_cost_weight,
            impact_cost_weight=impact_cost_weight,
            impact_cost_max=impact_cost_max,
            alive_bonus=alive_bonus,
            healthy_z_range=healthy_z_range,
            terminate_when_unhealthy=terminate_when_unhealthy,
            horizon=horizon,
        )
        self.goal_radius = check_finite(goal_radius, "goal_radius", positive=True)
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.log_scale_limit = check_finite(log_scale_limit, "log_scale_limit", non_negative=True)

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Goals at angles ~ U(0, pi) on the semicircle, then exponents ``~ U(-L, L)``, train first."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        n = n_tr + n_te
        phi = rng.uniform(0.0, np.pi, size=n)
        goals = self.goal_radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        tasks = np.concatenate([goals, self.sample_params(rng, n)], axis=1)
        return TaskSplit(train=tasks[:n_tr].copy(), test=tasks[n_tr:].copy())

    def com_xy(self, obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 planar centre of mass."""
        return last_dim(obs, self.obs_dim, "obs")[..., _COM].astype(np.float64)

    def achieved_goal(self, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64: the centre of mass reached (the hindsight goal; the dynamics stay the task's)."""
        return self.com_xy(next_obs)

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 distance of the centre of mass to the goal (``tasks[..., :2]``) after the step."""
        tasks = last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return np.linalg.norm(self.com_xy(next_obs) - tasks[..., :2], axis=-1)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "sparse"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        goal = goal_reward(self, kind, self.distance, tasks, next_obs, scale=self.success_radius)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        ctrl = self.ctrl_cost_weight * np.square(CTRL_SCALE * action).sum(-1)
        impact = np.minimum(self.impact_cost_weight * np.square(next_obs[..., _CFRC]).sum(-1), self.impact_cost_max)
        return (goal - ctrl - impact + self.alive_bonus).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``d <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius

    def episode_success(self, step_success: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``[n]`` bool: some valid step reached the goal (a goal task: :meth:`TaskFamily.episode_success`)."""
        return TaskFamily.episode_success(self, step_success, valid)


__all__ = ["CTRL_SCALE", "HumanoidDir", "HumanoidGoalParamsSparse"]
