"""HalfCheetah task families: target velocity (PEARL/MIER, with MIER's extrapolation splits), direction, and
MIER's negated joints. All run on Gymnasium's ``half_cheetah.xml`` with ``frame_skip=5`` (``dt = 0.05`` s).

**Observation** (20-D, oyster/MIER ``HalfCheetahEnv._get_obs``): ``qpos[1:]`` (8: rootz, rooty, six joint angles),
``qvel`` (9), then the torso position ``xpos["torso"]`` (3; its x equals ``qpos[0]``). Index 17 is the torso x,
so the forward velocity of a transition is ``(next_obs[17] - obs[17]) / dt``, the reference's finite difference of
``qpos[0]`` (computed on the float32 observations: an error below 1e-4 m/s for |x| < 64 m).

**Action**: 6 joint torques, normalised ``[-1, 1]`` = the model's ``ctrlrange`` (gear 120/90/60/120/60/30).

**Initial state**: ``qpos0 + U(-0.1, 0.1)``, ``qvel = 0.1 N(0, 1)``. Episodes never terminate; horizon 200.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from metarelabel.envs.base import TaskSplit
from metarelabel.envs.mujoco_base import MujocoFamily, _check_finite, _check_positive_int, _count

if TYPE_CHECKING:
    import mujoco

_TORSO_X = 17


class _HalfCheetahFamily(MujocoFamily):
    """Shared HalfCheetah model, observation and forward velocity."""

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
        obs = self._last_dim(obs, self.obs_dim, "obs").astype(np.float64)
        next_obs = self._last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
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

    Success: ``d <= success_radius``. Hindsight task: the achieved velocity ``[v]``. Never terminates.
    """

    name: ClassVar[str] = "cheetah-vel"
    task_dim: int = 1
    reward_kinds: tuple[str, ...] = ("dense", "sparse")

    def __init__(
        self,
        *,
        split: str = "pearl",
        ctrl_cost_weight: float = 0.05,
        success_radius: float = 0.3,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            split: one of :data:`CHEETAH_VEL_SPLITS` (``pearl``, ``mier``, ``medium``, ``hard``).
            ctrl_cost_weight: weight of ``||a||^2`` (oyster: ``0.5 * 1e-1``).
            success_radius: velocity tolerance of success and of the sparse reward (HFR: 0.3).
            horizon: episode length (PEARL: 200).

        Raises:
            ValueError: on an unknown split or an invalid number.
        """
        if split not in CHEETAH_VEL_SPLITS:
            raise ValueError(f"unknown split {split!r} for cheetah-vel; allowed: {', '.join(CHEETAH_VEL_SPLITS)}")
        self.split = split
        self.default_n_train = CHEETAH_VEL_SPLITS[split]["n_train"]
        self.default_n_test = CHEETAH_VEL_SPLITS[split]["n_test"]
        self.ctrl_cost_weight = _check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_radius = _check_finite(success_radius, "success_radius", positive=True)
        self.horizon = _check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Target velocities of the split (train drawn first, then test, from ``rng``).

        Returns:
            ``train`` ``[n_train, 1]`` and ``test`` ``[n_test, 1]`` float64 velocities.
        """
        spec = CHEETAH_VEL_SPLITS[self.split]
        n_tr = _count(n_train, self.default_n_train, "n_train")
        n_te = _count(n_test, self.default_n_test, "n_test")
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
        tasks = self._last_dim(tasks, 1, "tasks").astype(np.float64)
        return np.abs(self.forward_velocity(obs, next_obs) - tasks[..., 0])

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """See the class docstring; ``[...]`` float32, broadcasting over leading dims."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self._check_transition(tasks, obs, action, next_obs)
        d = self.velocity_error(tasks, obs, next_obs)
        c = self._ctrl_cost(self.ctrl_cost_weight, action)
        goal = -d if kind == "dense" else np.where(d <= self.success_radius, 2.0 - d, 0.0)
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

    Reward (``dense``): ``direction * v - ctrl_cost_weight * ||a||^2``. Success: ``direction * v > success_speed``.
    Hindsight task: ``[sign(v)]`` (``+1`` for ``v = 0``). The split uses both tasks for training *and* testing, as
    oyster does (``n_train = n_eval = 2``); it is the one family whose test tasks are not held out.
    """

    name: ClassVar[str] = "cheetah-dir"
    task_dim: int = 1
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 2
    default_n_test: int = 2

    def __init__(self, *, ctrl_cost_weight: float = 0.05, success_speed: float = 0.0, horizon: int = 200) -> None:
        """Build the family.

        Args:
            ctrl_cost_weight: weight of ``||a||^2`` (oyster: 0.05).
            success_speed: speed in the task's direction above which a step counts as a success.
            horizon: episode length (PEARL: 200).
        """
        self.ctrl_cost_weight = _check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_speed = _check_finite(success_speed, "success_speed", non_negative=True)
        self.horizon = _check_positive_int(horizon, "horizon")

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
        tasks, obs, action, next_obs = self._check_transition(tasks, obs, action, next_obs)
        v = self.forward_velocity(obs, next_obs)
        return (tasks[..., 0] * v - self._ctrl_cost(self.ctrl_cost_weight, action)).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``direction * v > success_speed``."""
        tasks = self._last_dim(tasks, 1, "tasks").astype(np.float64)
        return tasks[..., 0] * self.forward_velocity(obs, next_obs) > self.success_speed

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 1]`` float64: ``+1`` where the cheetah moved forward (or stood), ``-1`` where it moved back."""
        v = self.forward_velocity(obs, next_obs)
        return np.where(v >= 0.0, 1.0, -1.0)[..., None]


# --------------------------------------------------------------------------------------------- negated joints


def negated_joint_masks(
    n_joints: int, n_train_negated: int, n_test_negated: int, n_test: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """MIER's sign masks: train negates ``n_train_negated`` of the first ``n_joints - 1`` joints; test negates the
    last joint plus ``n_test_negated`` of the others (in ``itertools.combinations`` order).

    Args:
        n_joints: action dimension.
        n_train_negated: joints negated per train task (among the first ``n_joints - 1``).
        n_test_negated: joints negated per test task besides the last joint.
        n_test: keep only the first ``n_test`` test masks (MIER's ant keeps 15); None keeps all.

    Returns:
        ``(train [C(n-1, k_train), n], test [.., n])`` float64 masks of ``+1``/``-1``.
    """
    train = []
    for idx in itertools.combinations(range(n_joints - 1), n_train_negated):
        mask = np.ones(n_joints)
        mask[list(idx)] = -1.0
        train.append(mask)
    test = []
    for idx in itertools.combinations(range(n_joints - 1), n_test_negated):
        mask = np.ones(n_joints)
        mask[-1] = -1.0
        mask[list(idx)] = -1.0
        test.append(mask)
    if n_test is not None:
        test = test[:n_test]
    return np.stack(train), np.stack(test)


class NegatedJointsMixin:
    """Fixed sign-mask task sets: ``sample_tasks`` picks (seeded) subsets, ``controls`` applies the mask."""

    _train_masks: np.ndarray
    _test_masks: np.ndarray
    default_n_train: int
    default_n_test: int

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """All masks in MIER's order by default; fewer tasks are a sorted ``rng`` subset of them.

        Raises:
            ValueError: if more tasks are asked for than the set has.
        """
        out = []
        for masks, value, what in ((self._train_masks, n_train, "n_train"), (self._test_masks, n_test, "n_test")):
            n = _count(value, len(masks), what)
            if n > len(masks):
                raise ValueError(f"{what} must be <= {len(masks)} (the number of such masks), got {n}")
            idx = np.arange(len(masks)) if n == len(masks) else np.sort(rng.choice(len(masks), n, replace=False))
            out.append(masks[idx].copy())
        return TaskSplit(train=out[0], test=out[1])

    def controls(self, tasks: np.ndarray, action: np.ndarray, ctrl_range: np.ndarray) -> np.ndarray:
        """The task's sign mask times the normal control (``ctrl = mask * scale(a)``; symmetric ``ctrlrange``)."""
        base = MujocoFamily.controls(self, tasks, action, ctrl_range)  # type: ignore[arg-type]
        return np.asarray(tasks, dtype=np.float64) * base

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Not defined: a negated-joint task changes the dynamics, not a goal, so no transition "achieves" one."""
        raise NotImplementedError(
            "negated-joint families vary the dynamics; there is no hindsight task (relabel with a model instead)"
        )


class HalfCheetahNegatedJoints(NegatedJointsMixin, _HalfCheetahFamily):
    """MIER's ``cheetah-negated-joints``: run forward with some joints' controls negated.

    Task: a sign mask ``m`` over the 6 actuators; the simulator receives ``m * a``. Train: 3 of joints 0-4 negated
    (C(5, 3) = 10 tasks); test: joint 5 plus 2 of joints 0-4 (C(5, 2) = 10 tasks), so test tasks negate a joint
    never negated in training. Reward (``dense``, MIER): ``v - ctrl_cost_weight * ||a||^2``. Success:
    ``v > success_speed`` (default 1 m/s). No hindsight task. Never terminates. Dynamics vary, so PEARL needs
    ``s'`` in its context (the presets set ``use_next_obs_in_context``).
    """

    name: ClassVar[str] = "cheetah-negated-joints"
    task_dim: int = 6
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 10
    default_n_test: int = 10

    def __init__(self, *, ctrl_cost_weight: float = 0.1, success_speed: float = 1.0, horizon: int = 200) -> None:
        """Build the family.

        Args:
            ctrl_cost_weight: weight of ``||a||^2`` (MIER: 0.1).
            success_speed: forward speed above which a step counts as a success.
            horizon: episode length (200).
        """
        self.ctrl_cost_weight = _check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.success_speed = _check_finite(success_speed, "success_speed")
        self.horizon = _check_positive_int(horizon, "horizon")
        self._train_masks, self._test_masks = negated_joint_masks(6, 3, 2)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``v - c`` as float32 ``[...]`` (the mask does not change ``||a||^2``)."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self._check_transition(tasks, obs, action, next_obs)
        r = self.forward_velocity(obs, next_obs) - self._ctrl_cost(self.ctrl_cost_weight, action)
        return np.broadcast_to(r, np.broadcast_shapes(r.shape, tasks.shape[:-1])).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``v > success_speed``."""
        tasks = self._last_dim(tasks, self.task_dim, "tasks")
        ok = self.forward_velocity(obs, next_obs) > self.success_speed
        return np.broadcast_to(ok, np.broadcast_shapes(ok.shape, tasks.shape[:-1])).copy()


__all__ = [
    "CHEETAH_VEL_SPLITS",
    "HalfCheetahDir",
    "HalfCheetahNegatedJoints",
    "HalfCheetahVel",
    "NegatedJointsMixin",
    "negated_joint_masks",
]
