"""``example-line``: walk along a line to a goal ``g ~ U(-1, 1)``, ``x' = x + 0.1 clip(a, -1, 1)`` from ``x = 0``.

With ``d = |x' - g|``: ``dense`` reward ``-d``, ``sparse`` ``1 - d / r`` inside ``r = success_radius`` (else 0).
Success is ``d <= r``; the hindsight task of a transition is ``x'``; episodes never terminate. Everything is a
pure function of the transition, vectorised over any leading dimensions.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from metarelabel.envs import BatchedEnv, StepResult, TaskFamily, TaskSplit
from metarelabel.envs.helpers import check_positive_float, check_positive_int, last_dim, task_count


class LineGoal(TaskFamily):
    """1-D goal reaching (see the module docstring)."""

    name: ClassVar[str] = "example-line"
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn", "hindsight_task"})
    obs_dim: int = 1
    action_dim: int = 1
    task_dim: int = 1
    default_n_train: int = 20
    default_n_test: int = 5

    def __init__(self, *, success_radius: float = 0.1, horizon: int = 20) -> None:
        self.success_radius = check_positive_float(success_radius, "success_radius")
        self.horizon = check_positive_int(horizon, "horizon")

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        goals = rng.uniform(-1.0, 1.0, size=(n_tr + n_te, 1))
        return TaskSplit(train=goals[:n_tr], test=goals[n_tr:])

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        tasks = last_dim(tasks, 1, "tasks", np.float64)
        return np.abs(last_dim(next_obs, 1, "next_obs", np.float64) - tasks)[..., 0]

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        self.check_reward_kind(kind)
        d = self.distance(tasks, next_obs)
        if kind == "dense":
            return (-d).astype(np.float32)
        return np.where(d <= self.success_radius, 1.0 - d / self.success_radius, 0.0).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return self.distance(tasks, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return last_dim(next_obs, 1, "next_obs").astype(np.float64)

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        shape = np.broadcast_shapes(np.shape(tasks)[:-1], np.shape(next_obs)[:-1])
        return np.zeros(shape, dtype=bool)

    def make_env(self, n: int) -> LineGoalEnv:
        return LineGoalEnv(self, n)


class LineGoalEnv(BatchedEnv):
    """``n`` :class:`LineGoal` episodes stepped together; rewards come from the family's pure ``reward``."""

    def __init__(self, family: LineGoal, n: int) -> None:
        self.family = family
        self.n = check_positive_int(n, "n")
        self._tasks = np.zeros((self.n, 1))
        self._x = np.zeros((self.n, 1), dtype=np.float32)
        self._t = 0

    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        self._tasks = np.array(tasks, dtype=np.float64).reshape(self.n, 1)
        self._x = np.zeros((self.n, 1), dtype=np.float32)
        self._t = 0
        return self._x.copy()

    def step(self, action: np.ndarray) -> StepResult:
        fam = self.family
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(self.n, 1), -1.0, 1.0)
        obs, next_obs = self._x, (self._x + np.float32(0.1) * action).astype(np.float32)
        rewards = {kind: fam.reward(self._tasks, obs, action, next_obs, kind) for kind in fam.reward_kinds}
        self._x, self._t = next_obs, self._t + 1
        return StepResult(
            next_obs=next_obs.copy(),
            rewards=rewards,
            terminated=fam.terminated(self._tasks, obs, action, next_obs),
            truncated=np.full(self.n, self._t >= fam.horizon),
            success=fam.success(self._tasks, obs, action, next_obs),
        )
