"""Wheeled locomotion (MAESN/HTR ``wheeled-goal``): a two-wheeled differential-drive robot reaching goals on a
semicircle, on our own small MJCF model (:data:`WHEELED_XML`; MAESN's rllab asset is not used).

**Robot**: a box chassis (0.4 x 0.3 x 0.08 m, 2 kg) on a free joint, two hinge wheels (radius 0.1 m, 0.3 kg each,
0.38 m apart) driven by motors about the wheel axle (+y of the chassis, so positive torque on both wheels drives the
chassis along its +x heading), and a passive frictionless caster sphere under the rear of the chassis
(``priority="1"``, ``condim="1"``: its contact with the floor carries no friction whatever the floor's). Wheel
joints have viscous damping 0.05 N m s/rad, which with the 0.5 N m motors limits the wheel speed to 10 rad/s, i.e.
a top speed of about 1 m/s. ``timestep = 0.01`` (``implicitfast``), ``frame_skip = 5`` (``dt = 0.05`` s).

**Observation** (13-D): chassis ``x, y``; heading ``sin psi, cos psi``; chassis world velocity ``v_x, v_y``; yaw
rate (body-frame angular z velocity); ``sin, cos`` of the left and right wheel angles; left and right wheel angular
velocities. Everything is read from ``qpos``/``qvel``, so no ``mj_forward`` is needed after a step.

**Action**: 2 wheel torques (left, right), normalised ``[-1, 1]`` = ``ctrlrange`` ``[-1, 1]`` times gear 0.5 N m.

**Initial state**: at rest on the floor at the origin, heading +x, with ``x, y ~ U(-0.05, 0.05)``, yaw
``~ U(-0.1, 0.1)`` and wheel angles ``~ U(-0.1, 0.1)`` (the nominal height and orientation are kept: no drop).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.helpers import check_finite, check_positive_int, goal_reward, last_dim, task_count
from metarelabel.envs.mujoco_base import MujocoFamily

if TYPE_CHECKING:
    import mujoco

WHEELED_XML = """
<mujoco model="metarelabel-wheeled">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <geom friction="1 0.005 0.0001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <body name="chassis" pos="0 0 0.1">
      <freejoint name="root"/>
      <geom name="chassis" type="box" size="0.2 0.15 0.04" mass="2"/>
      <geom name="caster" type="sphere" pos="-0.15 0 -0.05" size="0.05" mass="0.1" friction="0 0 0" condim="1"
            priority="1"/>
      <body name="left_wheel" pos="0 0.19 0">
        <joint name="left_wheel" type="hinge" axis="0 1 0" damping="0.05"/>
        <geom name="left_wheel" type="cylinder" size="0.1 0.025" zaxis="0 1 0" mass="0.3"/>
      </body>
      <body name="right_wheel" pos="0 -0.19 0">
        <joint name="right_wheel" type="hinge" axis="0 1 0" damping="0.05"/>
        <geom name="right_wheel" type="cylinder" size="0.1 0.025" zaxis="0 1 0" mass="0.3"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="left_wheel" joint="left_wheel" gear="0.5" ctrlrange="-1 1"/>
    <motor name="right_wheel" joint="right_wheel" gear="0.5" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
"""The wheeled robot (see the module docstring). qpos: ``[x, y, z, qw, qx, qy, qz, left, right]``."""


class WheeledGoal(MujocoFamily):
    """Drive to a goal on the upper semicircle (MAESN's wheeled locomotion as used by HTR).

    Task: ``[g_x, g_y] = goal_radius (cos phi, sin phi)``, ``phi ~ U(0, pi)``; 100 train / 100 test (HTR §5: 100
    tasks each). With ``d = ||p' - g||`` the chassis' distance to the goal after the step, ``r = success_radius`` and
    ``extra = -ctrl_cost_weight ||a||^2 + survive_reward``:

    * ``dense``: ``-d + extra`` (HTR: "negative distance to the goal");
    * ``sparse``: ``1 - d / r`` if ``d <= r`` else ``0``, plus ``extra`` (in ``[0, 1]`` whatever ``r``).

    HTR keeps MAESN's "control cost, contact cost, and survive bonus" without values; here the contact cost is
    dropped (a wheeled robot's wheels are always in contact, so it would only penalise its weight) and
    ``survive_reward`` is 0 (it never terminates) [decisions]. Success: ``d <= r``. Hindsight task: ``p'``.

    Goal distance [decision]: ``goal_radius = 2``, ``success_radius = 0.5``. Under uniform random actions the
    robot dithers near the start (largest distance from the start in 200 steps: 0.3 m on average, 0.64 m at
    most over 64 episodes, measured), so random exploration essentially never
    reaches the goal region (at least 1.5 m away), as HTR A.4 requires, while a driving policy at ~1 m/s reaches
    any goal in about 3-4 s, well within the horizon of 200 steps (10 s) [decision: HTR gives none; PEARL's 200].
    """

    name: ClassVar[str] = "wheeled-goal"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    xml: ClassVar[str] = "<WHEELED_XML>"
    xml_string: ClassVar[str] = WHEELED_XML
    frame_skip: ClassVar[int] = 5
    timestep: ClassVar[float] = 0.01
    obs_dim: int = 13
    action_dim: int = 2
    task_dim: int = 2
    reward_kinds: tuple[str, ...] = ("dense", "sparse")
    default_n_train: int = 100
    default_n_test: int = 100

    def __init__(
        self,
        *,
        goal_radius: float = 2.0,
        success_radius: float = 0.5,
        ctrl_cost_weight: float = 0.01,
        survive_reward: float = 0.0,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius of the goal semicircle (2, see the class docstring).
            success_radius: radius of the success / sparse-reward region around the goal (0.5).
            ctrl_cost_weight: weight of ``||a||^2`` (small: 0.01).
            survive_reward: per-step bonus (0; the robot never terminates).
            horizon: episode length (200).
        """
        self.goal_radius = check_finite(goal_radius, "goal_radius", positive=True)
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.survive_reward = check_finite(survive_reward, "survive_reward")
        self.horizon = check_positive_int(horizon, "horizon")

    # -------------------------------------------------------------- simulator

    def initial_state(self, model: mujoco.MjModel, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """At rest at ``qpos0`` with small xy, yaw and wheel-angle noise (see the module docstring)."""
        qpos = np.tile(model.qpos0, (n, 1))
        qpos[:, :2] += rng.uniform(-0.05, 0.05, (n, 2))
        yaw = rng.uniform(-0.1, 0.1, n)
        qpos[:, 3:7] = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], axis=-1)
        qpos[:, 7:9] += rng.uniform(-0.1, 0.1, (n, 2))
        return qpos, np.zeros((n, model.nv))

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Nothing: the observation reads ``qpos`` and ``qvel`` only."""

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[x, y, sin psi, cos psi, v_x, v_y, yaw rate, sin/cos left, sin/cos right, wheel velocities]`` (13,)."""
        q, v = data.qpos, data.qvel
        w, x, y, z = q[3], q[4], q[5], q[6]
        psi = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        out[0:2] = q[0:2]
        out[2] = math.sin(psi)
        out[3] = math.cos(psi)
        out[4:6] = v[0:2]
        out[6] = v[5]
        out[7:11] = (math.sin(q[7]), math.cos(q[7]), math.sin(q[8]), math.cos(q[8]))
        out[11:13] = v[6:8]

    # ------------------------------------------------------------------ tasks

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` goals at angles ~ U(0, pi) on the semicircle, train first."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        phi = rng.uniform(0.0, np.pi, size=n_tr + n_te)
        goals = self.goal_radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        return TaskSplit(train=goals[:n_tr].copy(), test=goals[n_tr:].copy())

    # ---------------------------------------------------------------- rewards

    def chassis_xy(self, obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 chassis position in the plane."""
        return last_dim(obs, self.obs_dim, "obs")[..., :2].astype(np.float64)

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 distance of the chassis to the goal after the step."""
        tasks = last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return np.linalg.norm(self.chassis_xy(next_obs) - tasks[..., :2], axis=-1)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32."""
        goal = goal_reward(self, kind, self.distance, tasks, next_obs, scale=self.success_radius)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        extra = -self.ctrl_cost_weight * np.square(action).sum(-1) + self.survive_reward
        return (goal + extra).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``d <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64: the chassis position reached, ``p'``."""
        return self.chassis_xy(next_obs)


__all__ = ["WHEELED_XML", "WheeledGoal"]
