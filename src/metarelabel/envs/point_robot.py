"""The 2-D point robot of PEARL (oyster ``PointEnv`` / ``SparsePointEnv``) as a :class:`TaskFamily`.

The robot controls its position directly: ``s' = s + max_action * clip(a, -1, 1)``, with no clipping of
the state. A task is a goal ``g`` on the upper half-circle of radius ``goal_radius``. Rewards are computed
on the *new* state, with ``d = ||s' - g||``:

* ``dense``: ``-d``;
* ``sparse``: ``1 - d`` if ``d <= success_radius`` else ``0`` (in ``[1 - success_radius, 1]`` inside).

Episodes start at ``(0, 0)`` (oyster's sparse variant; ``dense_start=True`` gives oyster's dense ``PointEnv``
start, uniform in ``[-1, 1]^2``), never terminate, and are truncated after ``horizon`` steps.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from metarelabel.envs.base import BatchedEnv, StepResult, TaskFamily, TaskSplit
from metarelabel.envs.helpers import (
    check_positive_float,
    check_positive_int,
    goal_reward,
    last_dim,
    never_terminates,
    task_count,
)

_DIM = 2


class PointRobot(TaskFamily):
    """Goal-reaching 2-D point robot, goals evenly spaced on the upper half-circle (oyster sparse robot).

    Attributes:
        goal_radius: radius of the goal half-circle.
        success_radius: radius of the success disk around the goal (sparse reward > 0 inside it).
        horizon: episode length; episodes are truncated after this many steps.
        max_action: per-axis displacement of a full normalised action (``|a| = 1``).
        dense_start: start uniformly in ``[-1, 1]^2`` instead of at ``(0, 0)``.
    """

    name: ClassVar[str] = "point-robot"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    obs_dim: int = _DIM
    action_dim: int = _DIM
    task_dim: int = _DIM
    default_n_train: int = 80
    default_n_test: int = 20

    def __init__(
        self,
        *,
        goal_radius: float = 1.0,
        success_radius: float = 0.2,
        horizon: int = 20,
        max_action: float = 0.1,
        dense_start: bool = False,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius ``R > 0`` of the goal half-circle (oyster: 1.0; HTR's "far goal": 1.5).
            success_radius: radius ``> 0`` of the success disk around the goal (oyster: 0.2).
            horizon: episode length ``>= 1`` (oyster ``max_path_length``: 20).
            max_action: displacement ``> 0`` per axis of a full action (oyster: 0.1).
            dense_start: if True, episodes start uniformly in ``[-1, 1]^2`` (oyster dense ``PointEnv``),
                otherwise at ``(0, 0)``.

        Raises:
            ValueError: on a non-positive radius, horizon or action scale.
        """
        self.goal_radius = check_positive_float(goal_radius, "goal_radius")
        self.success_radius = check_positive_float(success_radius, "success_radius")
        self.horizon = check_positive_int(horizon, "horizon")
        self.max_action = check_positive_float(max_action, "max_action")
        if not isinstance(dense_start, bool | np.bool_):
            raise ValueError(f"dense_start must be a bool, got {dense_start!r}")
        self.dense_start = bool(dense_start)

    @classmethod
    def far_goal(cls, **overrides: Any) -> PointRobot:
        """HTR's harder setting: goals at radius 1.5, which random exploration essentially never reaches.

        Args:
            **overrides: any constructor argument (``goal_radius`` included) to change from the preset.
        """
        params: dict[str, Any] = {"goal_radius": 1.5}
        params.update(overrides)
        return cls(**params)

    # ------------------------------------------------------------------ tasks

    def goals(self, n: int) -> np.ndarray:
        """The ``n`` goals evenly spaced on the upper half-circle, both endpoints included, unshuffled.

        Args:
            n: number of goals (``>= 2`` to include both ``(R, 0)`` and ``(-R, 0)``; ``1`` gives ``(R, 0)``).

        Returns:
            ``[n, 2]`` float64 goals at angles ``linspace(0, pi, n)``.
        """
        n = check_positive_int(n, "number of goals")
        angles = np.linspace(0.0, np.pi, n)
        return self.goal_radius * np.stack([np.cos(angles), np.sin(angles)], axis=-1)

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Goals at angles ``linspace(0, pi, n_train + n_test)``, shuffled by ``rng``; train first, test last.

        Args:
            rng: generator for the shuffle (oyster used the global seed 1337).
            n_train: number of train goals (default 80).
            n_test: number of test goals (default 20).

        Returns:
            A split with ``train`` ``[n_train, 2]`` and ``test`` ``[n_test, 2]`` float64 goals (disjoint).
        """
        n_train = task_count(n_train, self.default_n_train, "n_train")
        n_test = task_count(n_test, self.default_n_test, "n_test")
        goals = self.goals(n_train + n_test)[rng.permutation(n_train + n_test)]
        return TaskSplit(train=goals[:n_train].copy(), test=goals[n_train:].copy())

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., 2]`` float64: the goal reached by each transition, i.e. its ``next_obs``."""
        return last_dim(next_obs, _DIM, "next_obs").astype(np.float64, copy=True)

    # --------------------------------------------------------------- rewards

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 Euclidean distance from each new position to its goal (broadcasts)."""
        tasks = last_dim(tasks, _DIM, "tasks", np.float64)
        next_obs = last_dim(next_obs, _DIM, "next_obs", np.float64)
        return np.linalg.norm(next_obs - tasks, axis=-1)

    def reward(
        self,
        tasks: np.ndarray,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        kind: str = "dense",
    ) -> np.ndarray:
        """Reward of transitions under goals, computed on the new state (``obs`` and ``action`` are unused).

        Args:
            tasks: ``[..., 2]`` goals.
            obs: ``[..., 2]`` positions before the step (unused).
            action: ``[..., 2]`` normalised actions (unused).
            next_obs: ``[..., 2]`` positions after the step.
            kind: ``"dense"`` (``-d``) or ``"sparse"`` (``1 - d`` if ``d <= success_radius`` else 0).

        Returns:
            ``[...]`` float32 rewards, the broadcast of the leading dims of ``tasks`` and ``next_obs``.
        """
        return goal_reward(self, kind, self.distance, tasks, next_obs).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: ``||next_obs - goal|| <= success_radius`` (broadcasts like :meth:`reward`)."""
        return self.distance(tasks, next_obs) <= self.success_radius

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: never (episodes end at the horizon only)."""
        return never_terminates(tasks, next_obs, _DIM)

    # ------------------------------------------------------------------- env

    def make_env(self, n: int) -> PointRobotEnv:
        """A batched environment of ``n`` parallel episodes."""
        return PointRobotEnv(self, n)


class PointRobotEnv(BatchedEnv):
    """``n`` point-robot episodes stepped together with numpy (no Python loop over episodes).

    Positions are kept in float32, so the rewards returned by :meth:`step` equal :meth:`PointRobot.reward`
    applied to the returned (stored) observations exactly.
    """

    def __init__(self, family: PointRobot, n: int) -> None:
        """Build ``n`` episodes; call :meth:`reset` before stepping.

        Args:
            family: the task family whose dynamics, rewards and horizon are used.
            n: number of parallel episodes (``>= 1``).
        """
        self.family = family
        self.n = check_positive_int(n, "n")
        self._tasks: np.ndarray | None = None
        self._state: np.ndarray | None = None
        self._t = 0

    @property
    def t(self) -> int:
        """Number of steps taken since the last :meth:`reset`."""
        return self._t

    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start ``n`` episodes.

        Args:
            tasks: ``[n, 2]`` goal of each episode.
            rng: generator for the start state (used only with ``dense_start``).

        Returns:
            ``[n, 2]`` float32 start positions.
        """
        tasks = np.asarray(tasks, dtype=np.float64)
        if tasks.shape != (self.n, _DIM):
            raise ValueError(f"tasks must have shape ({self.n}, {_DIM}), got {tasks.shape}")
        self._tasks = tasks.copy()
        if self.family.dense_start:
            self._state = rng.uniform(-1.0, 1.0, size=(self.n, _DIM)).astype(np.float32)
        else:
            self._state = np.zeros((self.n, _DIM), dtype=np.float32)
        self._t = 0
        return self._state.copy()

    def step(self, action: np.ndarray) -> StepResult:
        """Move every robot by ``max_action * clip(action, -1, 1)``.

        Args:
            action: ``[n, 2]`` normalised actions.

        Returns:
            The step's result; ``truncated`` is True on the ``horizon``-th step only, ``terminated`` never.

        Raises:
            RuntimeError: if called before :meth:`reset` or after the episodes were truncated.
            ValueError: on a wrongly shaped or non-finite action.
        """
        if self._state is None or self._tasks is None:
            raise RuntimeError("PointRobotEnv.step called before reset()")
        if self._t >= self.family.horizon:
            raise RuntimeError(
                f"episodes were truncated at the horizon ({self.family.horizon} steps); call reset() first"
            )
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.n, _DIM):
            raise ValueError(f"action must have shape ({self.n}, {_DIM}), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains non-finite values")
        action = np.clip(action, -1.0, 1.0)
        obs = self._state
        next_obs = (obs + np.float32(self.family.max_action) * action).astype(np.float32)
        rewards = {
            kind: self.family.reward(self._tasks, obs, action, next_obs, kind) for kind in self.family.reward_kinds
        }
        success = self.family.success(self._tasks, obs, action, next_obs)
        self._state = next_obs
        self._t += 1
        return StepResult(
            next_obs=next_obs.copy(),
            rewards=rewards,
            terminated=np.zeros(self.n, dtype=bool),
            truncated=np.full(self.n, self._t >= self.family.horizon, dtype=bool),
            success=success,
        )
