"""Adding a task family: a tiny 1-D goal-reaching family, registered at run time and stepped.

Run ``python examples/custom_family.py``. ``docs/envs.md`` ("Adding a family") walks through it, and
``tests/test_family_contract.py`` runs this file and checks the family against the contract every registered family
passes. Inside the library, the :func:`register_family` call is one line in ``envs/registry.py``'s ``FAMILIES``.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from metarelabel.envs import BatchedEnv, StepResult, TaskFamily, TaskSplit, make_family, register_family
from metarelabel.envs.helpers import (
    check_positive_float,
    check_positive_int,
    goal_reward,
    last_dim,
    never_terminates,
    task_count,
)


class LineGoal(TaskFamily):
    """Walk along a line to a goal ``g ~ U(-1, 1)``: ``x' = x + 0.1 clip(a, -1, 1)`` from ``x = 0``.

    With ``d = |x' - g|``: ``dense`` reward ``-d``, ``sparse`` ``1 - d / r`` inside ``r = success_radius`` (else 0).
    Success ``d <= r``; the hindsight task of a transition is ``x'``; episodes never terminate.
    """

    name: ClassVar[str] = "line-goal"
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
        return goal_reward(self, kind, self.distance, tasks, next_obs, scale=self.success_radius).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return self.distance(tasks, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return last_dim(next_obs, 1, "next_obs").astype(np.float64)

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return never_terminates(tasks, next_obs, self.task_dim)

    def make_env(self, n: int) -> LineGoalEnv:
        return LineGoalEnv(self, n)


class LineGoalEnv(BatchedEnv):
    """``n`` :class:`LineGoal` episodes stepped together (float32 positions, rewards from the pure ``reward``)."""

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


def main() -> None:
    """Register the family, then drive 4 episodes straight to their goals."""
    register_family("line-goal", LineGoal)
    fam = make_family("line-goal", success_radius=0.1)
    rng = np.random.default_rng(0)
    tasks = fam.sample_tasks(rng).train[:4]
    env = fam.make_env(4)
    obs = env.reset(tasks, rng)
    for t in range(fam.horizon):
        action = np.clip((tasks - obs) / 0.1, -1.0, 1.0).astype(np.float32)  # head for the goal
        res = env.step(action)
        obs = res.next_obs
        print(f"step {t + 1:2d}  sparse reward {np.round(res.rewards['sparse'], 2)}  success {res.success}")
    print(f"{fam!r}: success {res.success.all()}")


if __name__ == "__main__":
    main()
