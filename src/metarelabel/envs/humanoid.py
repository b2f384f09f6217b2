"""Humanoid-Dir (PEARL/MIER ``humanoid-dir``) on Gymnasium's ``humanoid.xml`` (PGS solver, RK4,
``timestep = 0.003``) with ``frame_skip=5`` (``dt = 0.015`` s).

**Observation** (378-D): oyster/gym-v2's 376 dims, ``qpos[2:]`` (22), ``qvel`` (23), ``cinert`` (14 x 10),
``cvel`` (14 x 6), ``qfrc_actuator`` (23), ``cfrc_ext`` (14 x 6), all bodies incl. the world, then the planar
centre of mass ``com_xy`` (2), which the reward needs and the reference read from the simulator.

**Action**: 17 joint torques, normalised ``[-1, 1]`` = ``ctrlrange`` ``[-0.4, 0.4]`` (so ``ctrl = 0.4 a``).

**Initial state**: ``qpos0 + U(-0.01, 0.01)``, ``qvel = U(-0.01, 0.01)``. Horizon 200.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.mujoco_base import (
    HealthyTerminationMixin,
    MujocoFamily,
    _check_bool,
    _check_finite,
    _check_positive_int,
    _count,
    along_direction,
)

if TYPE_CHECKING:
    import mujoco

_CFRC = slice(292, 376)
_COM = slice(376, 378)
CTRL_SCALE = 0.4
"""Half-width of the humanoid's ``ctrlrange`` (``ctrl = CTRL_SCALE * a``)."""


class HumanoidDir(HealthyTerminationMixin, MujocoFamily):
    """Run in a direction ``theta`` (PEARL/MIER ``humanoid-dir``).

    Task: ``[theta]``, ~ U(0, 2 pi). With ``c`` the centre of mass, ``u = (cos theta, sin theta)`` and
    ``ctrl = 0.4 a``, reward (``dense``, oyster/MIER): ``0.25 u . (c' - c) / timestep - 0.1 ||ctrl||^2
    - min(5e-7 ||cfrc_ext'||^2, 10) + 5``. The velocity term divides by the physics ``timestep`` (0.003 s), not
    ``dt``: it is ``1.25`` times the velocity along ``u`` (Gymnasium v5's ``forward_reward_weight``).
    Terminates when the torso height ``qpos[2] = obs[0]`` leaves ``[1, 2]`` (or the state is not finite).
    Success: speed along ``u`` above ``success_speed`` within ``angle_tol`` of ``u``. Hindsight task: the direction
    of the centre of mass's motion, in ``[0, 2 pi)``.
    """

    healthy_z_index = 0  # torso height qpos[2] (oyster drops the root xy from the observation)

    name: ClassVar[str] = "humanoid-dir"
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
        success_speed: float = 0.0,
        angle_tol: float = math.pi / 6,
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
            success_speed: speed along the direction (m/s) above which a step can count as a success.
            angle_tol: largest angle (radians) between the motion and the direction for a success.
            horizon: episode length (PEARL: 200).
        """
        self.lin_vel_factor = _check_finite(lin_vel_factor, "lin_vel_factor")
        self.ctrl_cost_weight = _check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.impact_cost_weight = _check_finite(impact_cost_weight, "impact_cost_weight", non_negative=True)
        self.impact_cost_max = _check_finite(impact_cost_max, "impact_cost_max", non_negative=True)
        self.alive_bonus = _check_finite(alive_bonus, "alive_bonus")
        lo, hi = (_check_finite(v, "healthy_z_range") for v in healthy_z_range)
        if not lo < hi:
            raise ValueError(f"healthy_z_range must be (low, high) with low < high, got {healthy_z_range!r}")
        self.healthy_z_range = (lo, hi)
        self.terminate_when_unhealthy = _check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.success_speed = _check_finite(success_speed, "success_speed", non_negative=True)
        self.angle_tol = _check_finite(angle_tol, "angle_tol", positive=True)
        self.horizon = _check_positive_int(horizon, "horizon")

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
        n_tr = _count(n_train, self.default_n_train, "n_train")
        n_te = _count(n_test, self.default_n_test, "n_test")
        d = rng.uniform(0.0, 2.0 * np.pi, size=n_tr + n_te)[:, None]
        return TaskSplit(train=d[:n_tr].copy(), test=d[n_tr:].copy())

    # ---------------------------------------------------------------- rewards

    def com_velocity(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 planar centre-of-mass velocity ``(c' - c) / dt``."""
        obs = self._last_dim(obs, self.obs_dim, "obs").astype(np.float64)
        next_obs = self._last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
        return (next_obs[..., _COM] - obs[..., _COM]) / self.dt

    def _along(self, tasks: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tasks = self._last_dim(tasks, 1, "tasks").astype(np.float64)
        return along_direction(tasks[..., 0], self.com_velocity(obs, next_obs))

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self._check_transition(tasks, obs, action, next_obs)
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
        return np.mod(np.arctan2(v[..., 1], v[..., 0]), 2.0 * np.pi)[..., None]


__all__ = ["CTRL_SCALE", "HumanoidDir"]
