"""DRaT's 3-D reaching arm with goal and parameters (``reacher3d-goal-params``; the paper's "Point-Robot-Goal-Params":
"control the arm of a 3D robot to reach random goals in 3D space", REFERENCE Part B §2.4).

DRaT gives no code and no details beyond that sentence; REFERENCE matches it to rand_param_envs' ``PR2Env`` reach
task (goal box, ``log_scale_limit`` 1, reward ``-||tip - goal||``). The PR2 asset needs mujoco-py, so the arm is
our own MJCF (:data:`REACHER3D_XML`). Every choice the paper leaves open is marked [decision] here and in
``docs/envs.md``:

* **Arm** [decision]: 4 hinge joints, shoulder at ``(0, 0, 1)``: shoulder yaw (world z, range ``±1.6``) and
  shoulder pitch (y, ``±1.6``) on the upper arm (0.4 m, 1 kg), elbow pitch (``±2.6``) on the forearm (0.4 m,
  0.6 kg), wrist pitch (``±2``) on the hand (0.2 m, 0.2 kg), fingertip site at the hand's end; reach 1 m. Gravity
  on; joint damping 1 N m s/rad and armature 0.01 on every joint; motors of gear 10 / 20 / 8 / 2 N m (about 1.8x
  the worst static gravity load at the heaviest masses of ``L = 1``). No contacts (``contype = conaffinity = 0``):
  the links pass through each other and there is no floor, so friction is not randomised.
  ``timestep = 0.01`` (``implicitfast``), ``frame_skip = 2`` (``dt = 0.02`` s).
* **Goal**: ``U((0.2, -0.4, 0.5), (0.5, 0.4, 1.5))`` (PR2's box, taken in the arm's frame with the shoulder at
  height 1): every goal lies 0.2-0.81 m from the shoulder, inside the reach.
* **Dynamics** (rand_param_envs multipliers, :class:`~metarelabel.envs.mixins.RandParamsMixin`): the 3 link
  masses (x 1.5^u), the 6 principal moments the joints turn the links about at ``qpos0`` (y and z of each link;
  x 1.5^u) and the 4 joint dampings (x 1.3^u), ``u ~ U(-L, L)``, ``L = 1`` (PR2's default). Task
  ``[g_x, g_y, g_z, u (13)]``.
* **Observation** (11-D): joint angles (4), joint velocities (4), fingertip position (3; the reward needs it).
  The goal is not observed. Initial state ``qpos0 + U(-0.1, 0.1)``, ``qvel = 0.1 N(0, 1)`` (arm straight out).
* **Rewards** with ``d = ||tip' - g||`` and ``r = success_radius = 0.1`` [decision: REFERENCE says "add a
  sparsity threshold"]: ``sparse`` ``1 - d / r`` if ``d <= r`` else 0, ``dense`` ``-d`` (PR2's), both minus
  ``ctrl_cost_weight ||a||^2`` (0 by default, as PR2). Success ``d <= r``. Never terminates.
* **Horizon** 200 steps (4 s; PEARL's default, DRaT uses PEARL's settings); 100 / 30 tasks (as
  ``ant-goal-params-sparse``) [decisions].

No hindsight task: the task includes dynamics parameters (as every randomised-dynamics family). A hindsight goal
(:class:`~metarelabel.envs.mixins.HindsightGoalMixin`): the fingertip position reached, with the task's own dynamics
(what HTR relabels here, DRaT's baseline).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.helpers import check_finite, check_positive_int, goal_reward, last_dim, task_count
from metarelabel.envs.mixins import HindsightGoalMixin, RandParamsMixin

if TYPE_CHECKING:
    import mujoco

REACHER3D_XML = """
<mujoco model="metarelabel-reacher3d">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast"/>
  <default>
    <joint type="hinge" damping="1" armature="0.01"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="pedestal" type="cylinder" fromto="0 0 0 0 0 0.95" size="0.05"/>
    <body name="upper_arm" pos="0 0 1">
      <joint name="shoulder_yaw" axis="0 0 1" range="-1.6 1.6"/>
      <joint name="shoulder_pitch" axis="0 1 0" range="-1.6 1.6"/>
      <geom name="upper_arm" fromto="0 0 0 0.4 0 0" mass="1"/>
      <body name="forearm" pos="0.4 0 0">
        <joint name="elbow" axis="0 1 0" range="-2.6 2.6"/>
        <geom name="forearm" fromto="0 0 0 0.4 0 0" mass="0.6"/>
        <body name="hand" pos="0.4 0 0">
          <joint name="wrist" axis="0 1 0" range="-2 2"/>
          <geom name="hand" fromto="0 0 0 0.2 0 0" size="0.02" mass="0.2"/>
          <site name="fingertip" pos="0.2 0 0" size="0.02"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_yaw" joint="shoulder_yaw" gear="10" ctrlrange="-1 1"/>
    <motor name="shoulder_pitch" joint="shoulder_pitch" gear="20" ctrlrange="-1 1"/>
    <motor name="elbow" joint="elbow" gear="8" ctrlrange="-1 1"/>
    <motor name="wrist" joint="wrist" gear="2" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
"""The reaching arm (see the module docstring). qpos: ``[yaw, shoulder pitch, elbow, wrist]``."""

GOAL_LOW = (0.2, -0.4, 0.5)
GOAL_HIGH = (0.5, 0.4, 1.5)
"""Corners of the goal box (rand_param_envs' PR2 reach task)."""


class Reacher3DGoalParams(HindsightGoalMixin, RandParamsMixin):
    """Reach a 3-D goal with the fingertip of a 4-joint arm whose masses, inertias and dampings vary per task.

    See the module docstring for the arm, the task ``[g (3), u (13)]``, observation and rewards.
    """

    name: ClassVar[str] = "reacher3d-goal-params"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_goal"})
    xml: ClassVar[str] = "<REACHER3D_XML>"
    xml_string: ClassVar[str] = REACHER3D_XML
    frame_skip: ClassVar[int] = 2
    timestep: ClassVar[float] = 0.01
    rand_fields: ClassVar[tuple[str, ...]] = ("body_mass", "body_inertia", "dof_damping")
    n_params: ClassVar[int] = 13
    param_offset: ClassVar[int] = 3
    goal_dim: ClassVar[int] = 3
    obs_dim: int = 11
    action_dim: int = 4
    task_dim: int = 3 + 13
    reward_kinds: tuple[str, ...] = ("sparse", "dense")
    default_n_train: int = 100
    default_n_test: int = 30

    def __init__(
        self,
        *,
        success_radius: float = 0.1,
        ctrl_cost_weight: float = 0.0,
        log_scale_limit: float = 1.0,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            success_radius: radius of the success / sparse-reward ball around the goal (0.1 m).
            ctrl_cost_weight: weight of ``||a||^2`` (0, as PR2's reach reward).
            log_scale_limit: ``L`` of the multipliers ``base ** U(-L, L)`` (PR2: 1).
            horizon: episode length (200).
        """
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.log_scale_limit = check_finite(log_scale_limit, "log_scale_limit", non_negative=True)
        self.horizon = check_positive_int(horizon, "horizon")

    # -------------------------------------------------------------- simulator

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """``mj_kinematics``: the fingertip position is all the observation derives."""
        import mujoco

        mujoco.mj_kinematics(model, data)

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[qpos (4), qvel (4), fingertip xyz (3)]`` (11,)."""
        out[0:4] = data.qpos
        out[4:8] = data.qvel
        out[8:11] = data.site_xpos[0]

    # ------------------------------------------------------------------ tasks

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` goals uniform in the box, then exponents ``~ U(-L, L)``, train first."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        n = n_tr + n_te
        goals = rng.uniform(GOAL_LOW, GOAL_HIGH, size=(n, 3))
        tasks = np.concatenate([goals, self.sample_params(rng, n)], axis=1)
        return TaskSplit(train=tasks[:n_tr].copy(), test=tasks[n_tr:].copy())

    # ---------------------------------------------------------------- rewards

    def fingertip(self, obs: np.ndarray) -> np.ndarray:
        """``[..., 3]`` float64 fingertip position."""
        return last_dim(obs, self.obs_dim, "obs")[..., 8:11].astype(np.float64)

    def achieved_goal(self, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 3]`` float64: the fingertip position reached (the hindsight goal; the dynamics stay the task's)."""
        return self.fingertip(next_obs)

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 distance of the fingertip to the goal (``tasks[..., :3]``) after the step."""
        tasks = last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return np.linalg.norm(self.fingertip(next_obs) - tasks[..., :3], axis=-1)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "sparse"
    ) -> np.ndarray:
        """See the module docstring; ``[...]`` float32."""
        goal = goal_reward(self, kind, self.distance, tasks, next_obs, scale=self.success_radius)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        return (goal - self.ctrl_cost_weight * np.square(action).sum(-1)).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``d <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius


__all__ = ["GOAL_HIGH", "GOAL_LOW", "REACHER3D_XML", "Reacher3DGoalParams"]
