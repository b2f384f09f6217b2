"""HalfCheetah task families: target velocity (PEARL/MIER, with MIER's extrapolation splits), direction, and
MIER's negated joints. All run on Gymnasium's ``half_cheetah.xml`` with ``frame_skip=5`` (``dt = 0.05`` s).

**Observation** (20-D, oyster/MIER ``HalfCheetahEnv._get_obs``): ``qpos[1:]`` (8: rootz, rooty, six joint angles),
``qvel`` (9), then the torso position ``xpos["torso"]`` (3; its x equals ``qpos[0]``). Index 17 is the torso x,
so the forward velocity of a transition is ``(next_obs[17] - obs[17]) / dt``, the reference's finite difference of
``qpos[0]`` (computed on the float32 observations: an error below 1e-4 m/s for |x| < 64 m).

**Action**: 6 joint torques, normalised ``[-1, 1]`` = the model's ``ctrlrange`` (gear 120/90/60/120/60/30).

**Initial state**: ``qpos0 + U(-0.1, 0.1)``, ``qvel = 0.1 N(0, 1)``. Episodes never terminate; horizon 200.

**Success**: every task here is kept, not reached (run at a velocity, in a direction, forward), so an episode
succeeds when its per-step success holds on at least ``success_fraction`` (0.8) of the steps of its second half
(:class:`~metarelabel.envs.mixins.SustainedSuccessMixin`), not when a single step passes (``docs/envs.md``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.helpers import (
    check_finite,
    check_fraction,
    check_positive_int,
    goal_reward,
    last_dim,
    task_count,
)
from metarelabel.envs.mixins import NegatedJointsMixin, SustainedSuccessMixin, negated_joint_masks
from metarelabel.envs.mujoco_base import MujocoFamily

if TYPE_CHECKING:
    import mujoco

_TORSO_X = 17


class _HalfCheetahFamily(SustainedSuccessMixin, MujocoFamily):
    """Shared HalfCheetah model, observation, forward velocity and sustained episode success."""

    xml: ClassVar[str] = "half_cheetah.xml"
    frame_skip: ClassVar[int] = 5
    timestep: ClassVar[float] = 0.01
    obs_dim: int = 20
    action_dim: int = 6

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Kinematics only: the observation reads ``qpos``, ``qvel`` and the torso position."""
        import mujoco

        mujoco.mj_kinematics(model, data)

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[qpos[1:], qvel, xpos[torso]]`` (20,)."""
        out[:8] = data.qpos[1:]
        out[8:17] = data.qvel
        out[17:20] = data.xpos[1]

    def forward_velocity(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 torso x-velocity of transitions, ``(next_obs[17] - obs[17]) / dt``."""
        obs = last_dim(obs, self.obs_dim, "obs").astype(np.float64)
        next_obs = last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
        return (next_obs[..., _TORSO_X] - obs[..., _TORSO_X]) / self.dt

    @staticmethod
    def _ctrl_cost(weight: float, action: np.ndarray) -> np.ndarray:
        return weight * np.square(np.asarray(action, dtype=np.float64)).sum(-1)


# --------------------------------------------------------------------------------------------- velocity

CHEETAH_VEL_SPLITS: dict[str, dict[str, Any]] = {
    "pearl": {"train": (0.0, 3.0), "test": (0.0, 3.0), "n_train": 100, "n_test": 30},
    "mier": {"train": (0.0, 1.0), "test": "grid", "n_train": 100, "n_test": 5},
    "medium": {"train": (0.0, 2.5), "test": (2.5, 3.0), "n_train": 100, "n_test": 30},
    "hard": {"train": (0.0, 1.5), "test": (2.5, 3.0), "n_train": 100, "n_test": 30},
}
"""Target-velocity splits. ``pearl``: PEARL/oyster, train and test ~ U[0, 3]. ``mier``: the MIER paper's
extrapolation setting, train ~ U(0, 1), test velocities 0.5, 1.0, ..., 2.5 (``linspace(0.5, 2.5, n_test)``).
``medium``/``hard``: MIER code's ``medium_OOD``/``hard_OOD``, train ~ U(0, 2.5) / U(0, 1.5), test ~ U(2.5, 3)."""


class HalfCheetahVel(_HalfCheetahFamily):
    """Run at a target velocity ``v*`` (PEARL ``cheetah-vel``; MIER's extrapolation splits via ``split``).

    Task: ``[v*]``. With ``v`` the torso's forward velocity, ``d = |v - v*|`` and ``c = ctrl_cost_weight * ||a||^2``:

    * ``dense`` (oyster/MIER): ``-d - c``;
    * ``sparse`` (HFR ``cheetah-vel-sparse``): ``2 - d`` if ``d <= success_radius`` else ``0``, minus ``c``.

    Success of a step: ``d <= success_radius`` (HFR's sparse band). Success of an episode: the velocity is tracked,
    ``d <= success_radius`` on at least ``success_fraction`` of the second half's steps (passing through ``v*``
    while accelerating is not tracking it). Hindsight task: the achieved velocity ``[v]``. Never terminates.
    """

    name: ClassVar[str] = "cheetah-vel"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    task_dim: int = 1
    reward_kinds: tuple[str, ...] = ("dense", "sparse")

    def __init__(
        self,
        *,
        split: str = "pearl",
        ctrl_cost_weight: float = 0.05,
        success_radius: float = 0.3,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            split: one of :data:`CHEETAH_VEL_SPLITS` (``pearl``, ``mier``, ``medium``, ``hard``).
            ctrl_cost_weight: weight of ``||a||^2`` (oyster: ``0.5 * 1e-1``).
            success_radius: velocity tolerance (m/s) of a step's success and of the sparse reward (HFR: 0.3).
            success_fraction: least share of the second half's steps within ``success_radius`` for an episode to
                succeed, in ``(0, 1]``.
            horizon: episode length (PEARL: 200).

        Raises:
            ValueError: on an unknown split or an invalid number.
        """
        if split not in CHEETAH_VEL_SPLITS:
            raise ValueError(f"unknown split {split!r} for cheetah-vel; allowed: {', '.join(CHEETAH_VEL_SPLITS)}")
        self.split = split
        self.default_n_train = CHEETAH_VEL_SPLITS[split]["n_train"]
        self.default_n_test = CHEETAH_VEL_SPLITS[split]["n_test"]
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_radius = check_finite(success_radius, "success_radius", positive=True)
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Target velocities of the split (train drawn first, then test, from ``rng``).

        Returns:
            ``train`` ``[n_train, 1]`` and ``test`` ``[n_test, 1]`` float64 velocities.
        """
        spec = CHEETAH_VEL_SPLITS[self.split]
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        lo, hi = spec["train"]
        train = rng.uniform(float(lo), float(hi), size=n_tr)
        if spec["test"] == "grid":
            test = np.linspace(0.5, 2.5, n_te) if n_te > 1 else np.array([0.5])
        else:
            lo, hi = spec["test"]
            test = rng.uniform(float(lo), float(hi), size=n_te)
        return TaskSplit(train=train[:, None].astype(np.float64), test=test[:, None].astype(np.float64))

    def velocity_error(self, tasks: np.ndarray, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 ``|v - v*|``."""
        tasks = last_dim(tasks, 1, "tasks").astype(np.float64)
        return np.abs(self.forward_velocity(obs, next_obs) - tasks[..., 0])

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32, broadcasting over leading dims."""
        goal = goal_reward(self, kind, self.velocity_error, tasks, obs, next_obs, bonus=2.0)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        c = self._ctrl_cost(self.ctrl_cost_weight, action)
        return (goal - c).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``|v - v*| <= success_radius``."""
        return self.velocity_error(tasks, obs, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 1]`` float64: the velocity each transition ran at."""
        return self.forward_velocity(obs, next_obs)[..., None]


# --------------------------------------------------------------------------------------------- direction


class HalfCheetahDir(_HalfCheetahFamily):
    """Run forward or backward (PEARL/oyster ``cheetah-dir``): two tasks, ``[+1]`` and ``[-1]``.

    Reward (``dense``): ``direction * v - ctrl_cost_weight * ||a||^2``. Success of a step: ``direction * v >
    success_speed`` (1 m/s); of an episode: on at least ``success_fraction`` of the second half's steps (it kept
    running that way). Hindsight task: ``[sign(v)]`` (``+1`` for ``v = 0``); it is a success of the transition
    where ``|v| > success_speed`` (a slower transition solves neither task). The split uses both tasks for training
    *and* testing, as oyster does (``n_train = n_eval = 2``); it is the one family whose test tasks are not held out.
    """

    name: ClassVar[str] = "cheetah-dir"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    task_dim: int = 1
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 2
    default_n_test: int = 2

    def __init__(
        self,
        *,
        ctrl_cost_weight: float = 0.05,
        success_speed: float = 1.0,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            ctrl_cost_weight: weight of ``||a||^2`` (oyster: 0.05).
            success_speed: speed (m/s) in the task's direction above which a step counts as a success (1: a slow
                trot; random actions reach it on a few isolated steps, trained cheetahs run several times faster).
            success_fraction: least share of the second half's steps that must succeed for an episode to succeed.
            horizon: episode length (PEARL: 200).
        """
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_speed = check_finite(success_speed, "success_speed", non_negative=True)
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Both directions as train and as test tasks (``rng`` is unused; counts other than 2 are rejected)."""
        for value, what in ((n_train, "n_train"), (n_test, "n_test")):
            if value is not None and value != 2:
                raise ValueError(f"cheetah-dir has exactly 2 tasks (forward, backward); {what} must be 2, got {value}")
        tasks = np.array([[1.0], [-1.0]])
        return TaskSplit(train=tasks.copy(), test=tasks.copy())

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``direction * v - c`` as float32 ``[...]``."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        v = self.forward_velocity(obs, next_obs)
        return (tasks[..., 0] * v - self._ctrl_cost(self.ctrl_cost_weight, action)).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``direction * v > success_speed``."""
        tasks = last_dim(tasks, 1, "tasks").astype(np.float64)
        return tasks[..., 0] * self.forward_velocity(obs, next_obs) > self.success_speed

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 1]`` float64: ``+1`` where the cheetah moved forward (or stood), ``-1`` where it moved back."""
        v = self.forward_velocity(obs, next_obs)
        return np.where(v >= 0.0, 1.0, -1.0)[..., None]


# --------------------------------------------------------------------------------------------- negated joints


class HalfCheetahNegatedJoints(NegatedJointsMixin, _HalfCheetahFamily):
    """MIER's ``cheetah-negated-joints``: run forward with some joints' controls negated.

    Task: a sign mask ``m`` over the 6 actuators; the simulator receives ``m * a``. Train: 3 of joints 0-4 negated
    (C(5, 3) = 10 tasks); test: joint 5 plus 2 of joints 0-4 (C(5, 2) = 10 tasks), so test tasks negate a joint
    never negated in training. Reward (``dense``, MIER): ``v - ctrl_cost_weight * ||a||^2``. Success of a step:
    ``v > success_speed`` (default 1 m/s); of an episode: on at least ``success_fraction`` of the second half's
    steps. No hindsight task. Never terminates. Dynamics vary, so PEARL needs
    ``s'`` in its context (the presets set ``use_next_obs_in_context``).
    """

    name: ClassVar[str] = "cheetah-negated-joints"
    task_dim: int = 6
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 10
    default_n_test: int = 10

    def __init__(
        self,
        *,
        ctrl_cost_weight: float = 0.1,
        success_speed: float = 1.0,
        success_fraction: float = 0.8,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            ctrl_cost_weight: weight of ``||a||^2`` (MIER: 0.1).
            success_speed: forward speed (m/s) above which a step counts as a success (as ``cheetah-dir``).
            success_fraction: least share of the second half's steps that must succeed for an episode to succeed.
            horizon: episode length (200).
        """
        self.ctrl_cost_weight = check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_speed = check_finite(success_speed, "success_speed")
        self.success_fraction = check_fraction(success_fraction, "success_fraction")
        self.horizon = check_positive_int(horizon, "horizon")
        self.train_masks, self.test_masks = negated_joint_masks(6, 3, 2)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``v - c`` as float32 ``[...]`` (the mask does not change ``||a||^2``)."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self.check_transition(tasks, obs, action, next_obs)
        r = self.forward_velocity(obs, next_obs) - self._ctrl_cost(self.ctrl_cost_weight, action)
        return np.broadcast_to(r, np.broadcast_shapes(r.shape, tasks.shape[:-1])).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``v > success_speed``."""
        tasks = last_dim(tasks, self.task_dim, "tasks")
        ok = self.forward_velocity(obs, next_obs) > self.success_speed
        return np.broadcast_to(ok, np.broadcast_shapes(ok.shape, tasks.shape[:-1])).copy()


__all__ = ["CHEETAH_VEL_SPLITS", "HalfCheetahDir", "HalfCheetahNegatedJoints", "HalfCheetahVel"]
