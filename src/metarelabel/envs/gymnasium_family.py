"""Any Gymnasium environment as a task family: a Gymnasium id plus per-task keyword arguments.

A task is a set of keyword arguments of ``gymnasium.make`` (Pendulum's gravity ``g``, a MuJoCo env's
``forward_reward_weight``, ...), given as a list (``tasks=[{"g": 9.8}, {"g": 4.0}, ...]``) or drawn by a callback
(``task_fn(rng, n) -> n dicts``). Its task vector is the values of those keys in sorted order. The ``n`` episodes of
:meth:`GymTaskFamily.make_env` are ``n`` sub-environments of a ``gymnasium.vector.SyncVectorEnv``, rebuilt when the
tasks of a reset differ from the previous reset's (building a classic-control or MuJoCo env costs well under the
time of its episode); actions in ``[-1, 1]`` are scaled to the env's ``Box`` action space.

What such a family can do is declared in its capabilities, so that an algorithm that needs more is refused before
any work starts (``metarelabel.config.validate``):

* ``reward_fn`` only with a ``reward_fn(tasks, obs, action, next_obs)`` callback equal to the env's own reward: a
  Gymnasium env computes its reward inside ``step``, so without one the family cannot be relabelled and only
  strategies that relabel nothing (``pearl``) accept it;
* ``termination_fn`` with a ``terminated_fn`` callback, ``hindsight_task`` with a ``hindsight_fn`` callback;
* success is ``success_fn(tasks, obs, action, next_obs)`` where given, else the env's ``info["is_success"]`` in
  ``step`` (False where absent); the pure :meth:`GymTaskFamily.success` needs ``success_fn``.

The env's reward is the ``dense`` reward kind (the only one). Episodes last ``horizon`` steps (default: the id's
``max_episode_steps``); an episode the env ends earlier is reported terminated from then on, also when the env
calls it a truncation (it cannot be continued), and the collector masks its later steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from metarelabel.envs.base import BatchedEnv, StepResult, TaskFamily, TaskSplit
from metarelabel.envs.helpers import check_positive_int, task_count

TaskParams = Mapping[str, float]
PureFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class GymTaskFamily(TaskFamily):
    """A task family over a Gymnasium id (see the module docstring).

    Attributes:
        env_id: the Gymnasium id.
        task_keys: the ``gymnasium.make`` keyword arguments that make a task, in task-vector order.
        tasks: the fixed task list (None with ``task_fn``).
        make_kwargs: keyword arguments shared by every task.
    """

    name: ClassVar[str] = "gymnasium"
    reward_kinds: tuple[str, ...] = ("dense",)

    def __init__(
        self,
        *,
        env_id: str = "Pendulum-v1",
        tasks: Sequence[TaskParams] | None = None,
        task_fn: Callable[[np.random.Generator, int], Sequence[TaskParams]] | None = None,
        task_keys: Sequence[str] | None = None,
        horizon: int | None = None,
        n_train: int | None = None,
        n_test: int | None = None,
        make_kwargs: Mapping[str, Any] | None = None,
        reward_fn: PureFn | None = None,
        success_fn: PureFn | None = None,
        terminated_fn: PureFn | None = None,
        hindsight_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    ) -> None:
        """Build the family (one env is made once, to read its spaces and horizon).

        Args:
            env_id: a registered Gymnasium id with ``Box`` observation and action spaces.
            tasks: the tasks, each a dict of ``gymnasium.make`` keyword arguments with the same keys; a split draws
                ``n_train + n_test`` of them without replacement. Default (without ``task_fn``): one task, ``{}``.
            task_fn: instead of ``tasks``: ``task_fn(rng, n)`` returns ``n`` such dicts (new tasks per split).
            task_keys: the task keys in task-vector order (default: the sorted keys of the first task).
            horizon: episode length (default: the id's ``max_episode_steps``).
            n_train, n_test: default split sizes (default: 4/5 and 1/5 of ``tasks``; 20 and 5 with ``task_fn``).
            make_kwargs: ``gymnasium.make`` keyword arguments of every task.
            reward_fn, success_fn, terminated_fn: pure functions of ``(tasks [..., task_dim], obs, action,
                next_obs)`` (``action`` normalised to ``[-1, 1]``), equal to the env's reward, success and
                termination; each adds its capability.
            hindsight_fn: ``(obs, action, next_obs) -> [..., task_dim]`` task each transition achieved.

        Raises:
            ValueError: on both or malformed tasks, a non-``Box`` space, or bad sizes.
        """
        if tasks is not None and task_fn is not None:
            raise ValueError("give tasks or task_fn, not both")
        self.env_id = str(env_id)
        self.task_fn = task_fn
        self.make_kwargs = dict(make_kwargs or {})
        self.reward_fn, self.success_fn, self.terminated_fn, self.hindsight_fn = (
            reward_fn,
            success_fn,
            terminated_fn,
            hindsight_fn,
        )
        probe_tasks = list(tasks) if tasks is not None else (task_fn(np.random.default_rng(0), 1) if task_fn else [{}])
        if not probe_tasks:
            raise ValueError("tasks must hold at least one task")
        self.task_keys = tuple(task_keys) if task_keys is not None else tuple(sorted(probe_tasks[0]))
        self.tasks = None if tasks is None else np.stack([self._vector(t) for t in probe_tasks])
        self.task_dim = len(self.task_keys)
        env = gym.make(self.env_id, **{**self.make_kwargs, **dict(probe_tasks[0])})
        try:
            obs_space, act_space = env.observation_space, env.action_space
            spec_horizon = env.spec.max_episode_steps if env.spec is not None else None
        finally:
            env.close()
        if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
            raise ValueError(f"{self.env_id}: observation and action spaces must be Box, got {obs_space}, {act_space}")
        self.obs_dim = int(np.prod(obs_space.shape))
        self.action_dim = int(np.prod(act_space.shape))
        self.action_low = np.asarray(act_space.low, np.float32).reshape(-1)
        self.action_high = np.asarray(act_space.high, np.float32).reshape(-1)
        if not (np.isfinite(self.action_low).all() and np.isfinite(self.action_high).all()):
            raise ValueError(f"{self.env_id}: the action space must be bounded, got {act_space}")
        if horizon is None and spec_horizon is None:
            raise ValueError(f"{self.env_id} has no max_episode_steps: give horizon")
        self.horizon = check_positive_int(horizon if horizon is not None else spec_horizon, "horizon")
        n_all = len(probe_tasks) if tasks is not None else 25
        self.default_n_test = check_positive_int(n_test, "n_test") if n_test else max(1, n_all // 5)
        self.default_n_train = (
            check_positive_int(n_train, "n_train") if n_train else max(1, n_all - self.default_n_test)
        )
        caps = {"reward_fn"} if reward_fn else set()
        caps |= {"termination_fn"} if terminated_fn else set()
        caps |= {"hindsight_task", "hindsight_goal"} if hindsight_fn else set()
        self.capabilities = frozenset(caps)  # type: ignore[misc]  # per instance: what the callbacks provide

    @classmethod
    def factory(cls, **fixed: Any) -> Callable[..., GymTaskFamily]:
        """A constructor with ``fixed`` arguments (callbacks, say) for ``register_family``; config ``env.params``
        add to or override them."""
        return partial(cls, **fixed)

    # ------------------------------------------------------------------ tasks

    def _vector(self, params: TaskParams) -> np.ndarray:
        missing = [k for k in self.task_keys if k not in params]
        if missing or len(params) != len(self.task_keys):
            raise ValueError(f"task {dict(params)!r} must have exactly the keys {list(self.task_keys)}")
        return np.array([float(params[k]) for k in self.task_keys], dtype=np.float64)

    def params_of(self, task: np.ndarray) -> dict[str, float]:
        """``gymnasium.make`` keyword arguments of a ``[task_dim]`` task vector."""
        return {k: float(v) for k, v in zip(self.task_keys, np.asarray(task, np.float64), strict=True)}

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` distinct tasks of the list (shuffled by ``rng``), or drawn by ``task_fn``."""
        n_tr = task_count(n_train, self.default_n_train, "n_train")
        n_te = task_count(n_test, self.default_n_test, "n_test")
        if self.tasks is not None:
            if n_tr + n_te > len(self.tasks):
                raise ValueError(f"{n_tr} train + {n_te} test tasks asked of a list of {len(self.tasks)}")
            chosen = self.tasks[rng.permutation(len(self.tasks))[: n_tr + n_te]]
        else:
            assert self.task_fn is not None
            chosen = np.stack([self._vector(t) for t in self.task_fn(rng, n_tr + n_te)])
        return TaskSplit(train=chosen[:n_tr].copy(), test=chosen[n_tr:].copy())

    # ------------------------------------------------------------------ pure functions

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """The ``reward_fn`` callback's reward (float32).

        Raises:
            NotImplementedError: without ``reward_fn``: the env's reward is not a pure function here, so it cannot
                be relabelled (the family lacks the ``reward_fn`` capability).
        """
        self.check_reward_kind(kind)
        if self.reward_fn is None:
            raise NotImplementedError(
                f"{self.env_id} family has no pure reward (give reward_fn); it cannot be relabelled"
            )
        return np.asarray(self.reward_fn(tasks, obs, action, next_obs), dtype=np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``success_fn``'s success; False everywhere without it."""
        if self.success_fn is not None:
            return np.asarray(self.success_fn(tasks, obs, action, next_obs), dtype=bool)
        return np.zeros(np.broadcast_shapes(np.shape(tasks)[:-1], np.shape(next_obs)[:-1]), dtype=bool)

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        if self.hindsight_fn is None:
            raise NotImplementedError(f"{self.env_id} family has no hindsight_task (give hindsight_fn)")
        return np.asarray(self.hindsight_fn(obs, action, next_obs), dtype=np.float64)

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        if self.terminated_fn is None:
            raise NotImplementedError(f"{self.env_id} family has no pure termination function (give terminated_fn)")
        return np.asarray(self.terminated_fn(tasks, obs, action, next_obs), dtype=bool)

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """``[..., action_dim]`` normalised actions (clipped to ``[-1, 1]``) -> the env's action range."""
        a = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        return self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low)

    def make_env(self, n: int) -> GymBatchedEnv:
        return GymBatchedEnv(self, n)

    def __repr__(self) -> str:
        return f"GymTaskFamily(env_id={self.env_id!r}, task_keys={self.task_keys!r}, horizon={self.horizon})"


class GymBatchedEnv(BatchedEnv):
    """``n`` episodes of a :class:`GymTaskFamily` as the sub-environments of a ``SyncVectorEnv``."""

    def __init__(self, family: GymTaskFamily, n: int) -> None:
        self.family = family
        self.n = check_positive_int(n, "n")
        self.vec: gym.vector.SyncVectorEnv | None = None
        self._built_for: np.ndarray | None = None
        self._tasks = np.zeros((self.n, family.task_dim))
        self._obs = np.zeros((self.n, family.obs_dim), np.float32)
        self._done = np.zeros(self.n, bool)
        self._t = 0

    def _build(self, tasks: np.ndarray) -> gym.vector.SyncVectorEnv:
        fam = self.family
        if self.vec is not None and self._built_for is not None and np.array_equal(self._built_for, tasks):
            return self.vec
        if self.vec is not None:
            self.vec.close()
        makers = [
            partial(gym.make, fam.env_id, **{"max_episode_steps": fam.horizon, **fam.make_kwargs, **fam.params_of(t)})
            for t in tasks
        ]
        self.vec = gym.vector.SyncVectorEnv(makers, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
        self._built_for = tasks.copy()
        return self.vec

    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        self._tasks = np.array(tasks, dtype=np.float64).reshape(self.n, self.family.task_dim)
        vec = self._build(self._tasks)
        obs, _ = vec.reset(seed=int(rng.integers(0, 2**31 - 1)))
        self._obs = np.asarray(obs, np.float32).reshape(self.n, -1)
        self._done[:] = False
        self._t = 0
        return self._obs.copy()

    def step(self, action: np.ndarray) -> StepResult:
        if self.vec is None:
            raise RuntimeError("reset before step")
        fam = self.family
        a = np.asarray(action, np.float32).reshape(self.n, fam.action_dim)
        obs, reward, term, trunc, info = self.vec.step(fam.scale_action(a))
        self._t += 1
        next_obs = np.asarray(obs, np.float32).reshape(self.n, -1)
        reward = np.asarray(reward, np.float32)
        ended = np.asarray(term, bool) | (np.asarray(trunc, bool) & (self._t < fam.horizon))
        # an episode that ended before keeps its last observation and reports terminated (the sub-env autoresets)
        next_obs[self._done] = self._obs[self._done]
        reward = np.where(self._done, np.float32(0.0), reward)
        terminated = self._done | ended
        if fam.success_fn is not None:
            success = fam.success(self._tasks, self._obs, a, next_obs)
        else:
            success = np.asarray(info.get("is_success", np.zeros(self.n, bool)), bool) & ~self._done
        self._obs, self._done = next_obs, terminated.copy()
        return StepResult(
            next_obs=next_obs.copy(),
            rewards={"dense": reward},
            terminated=terminated,
            truncated=np.full(self.n, self._t >= fam.horizon) & ~terminated,
            success=success,
        )
