"""DRaT's ``Humanoid-Goal-Params-Sparse``: the humanoid walks to a goal on the upper semicircle under randomised
dynamics (REFERENCE Part B §2.4: "goals on a semicircle"; the sparse structure of the ant's, "with radius and
threshold to be tuned so that random exploration rarely succeeds").

Built on :class:`~metarelabel.envs.humanoid.HumanoidDir` (Gymnasium's ``humanoid.xml``, ``dt = 0.015`` s, the 378-D
observation whose last two entries are the planar centre of mass ``c``, health check torso height in ``[1, 2]``,
termination when unhealthy) and :class:`~metarelabel.envs.rand_params.RandParamsMixin` (rand_param_envs
multipliers). What DRaT leaves open, all [decision]:

* **Goal**: ``goal_radius (cos phi, sin phi)``, ``phi ~ U(0, pi)``, ``goal_radius = 1.5``, ``success_radius =
  0.5``; the centre of mass is what reaches it. Under uniform random actions the humanoid falls and the episode
  terminates after about 25 steps with the centre of mass 0.06 m from the start on average and 0.2 m at most (32
  episodes, measured; even without termination, flailing on the floor for 200 steps, at most 1.07 m and no
  success), so random exploration never gets within 0.5 of a goal (1 m of travel needed), while a walking
  policy needs only about 0.35 m/s to get there within the 200-step (3 s) horizon.
* **Reward** with ``d = ||c' - g||``: goal term ``sparse`` ``1 - d / r`` if ``d <= r`` else 0 (``r =
  success_radius``), ``dense`` ``-d``; plus the humanoid's terms ``-0.1 ||ctrl||^2 - min(5e-7 ||cfrc_ext'||^2, 10)
  + 5`` (alive bonus), as ``humanoid-dir`` without its velocity term. Success ``d <= r``.
* **Dynamics**: ``body_mass`` (13 bodies), ``body_inertia`` (all 39 principal moments: the free root turns every
  body about every axis) and ``dof_damping`` (the 17 hinge dofs), ``u ~ U(-L, L)`` with ``L = 1`` (as
  ``ant-goal-params-sparse``). ``geom_friction`` is **not** randomised: the humanoid's geoms have the floor's
  sliding friction 1 and MuJoCo takes the larger of the two geoms' coefficients, so a multiplier below 1 would
  have no effect. Task ``[g_x, g_y, u (69)]``.
* 100 train / 30 test tasks (as ``humanoid-dir`` and ``ant-goal-params-sparse``). No hindsight task (the task
  includes dynamics).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.humanoid import _CFRC, _COM, CTRL_SCALE, HumanoidDir
from metarelabel.envs.mujoco_base import _check_finite, _count
from metarelabel.envs.rand_params import RandParamsMixin


class HumanoidGoalParamsSparse(RandParamsMixin, HumanoidDir):
    """Humanoid reaching goals on a semicircle under randomised dynamics; see the module docstring."""

    name: ClassVar[str] = "humanoid-goal-params-sparse"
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
            goal_radius: radius of the goal semicircle (1.5, see the module docstring).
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
        self.goal_radius = _check_finite(goal_radius, "goal_radius", positive=True)
        self.success_radius = _check_finite(success_radius, "success_radius", positive=True)
        self.log_scale_limit = _check_finite(log_scale_limit, "log_scale_limit", non_negative=True)

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Goals at angles ~ U(0, pi) on the semicircle, then exponents ``~ U(-L, L)``, train first."""
        n_tr = _count(n_train, self.default_n_train, "n_train")
        n_te = _count(n_test, self.default_n_test, "n_test")
        n = n_tr + n_te
        phi = rng.uniform(0.0, np.pi, size=n)
        goals = self.goal_radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        tasks = np.concatenate([goals, self.sample_params(rng, n)], axis=1)
        return TaskSplit(train=tasks[:n_tr].copy(), test=tasks[n_tr:].copy())

    def com_xy(self, obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64 planar centre of mass."""
        return self._last_dim(obs, self.obs_dim, "obs")[..., _COM].astype(np.float64)

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 distance of the centre of mass to the goal (``tasks[..., :2]``) after the step."""
        tasks = self._last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return np.linalg.norm(self.com_xy(next_obs) - tasks[..., :2], axis=-1)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "sparse"
    ) -> np.ndarray:
        """See the module docstring; ``[...]`` float32."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self._check_transition(tasks, obs, action, next_obs)
        d = self.distance(tasks, next_obs)
        r = self.success_radius
        goal = -d if kind == "dense" else np.where(d <= r, 1.0 - d / r, 0.0)
        ctrl = self.ctrl_cost_weight * np.square(CTRL_SCALE * action).sum(-1)
        impact = np.minimum(self.impact_cost_weight * np.square(next_obs[..., _CFRC]).sum(-1), self.impact_cost_max)
        return (goal - ctrl - impact + self.alive_bonus).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``d <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius


__all__ = ["HumanoidGoalParamsSparse"]
