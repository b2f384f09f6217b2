"""A plain single-episode Gymnasium environment over any :class:`~metarelabel.envs.base.TaskFamily`."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from metarelabel.envs.base import BatchedEnv, TaskFamily


class FamilyEnv(gym.Env[np.ndarray, np.ndarray]):
    """One episode at a time of a task family, through the Gymnasium API.

    The task is either fixed (constructor ``task``, :meth:`set_task`, or ``options={"task": ...}`` in
    :meth:`reset`) or, while none was fixed, drawn anew at every :meth:`reset` from the family's default
    train split using ``self.np_random``. ``step`` returns the reward of ``reward_kind``; ``info`` holds
    every reward kind (``"reward_<kind>"``), ``"success"`` and ``"task"``.

    Attributes:
        family: the task family.
        reward_kind: the reward kind returned by :meth:`step`.
        observation_space: ``Box(-inf, inf, (obs_dim,), float32)``.
        action_space: ``Box(-1, 1, (action_dim,), float32)``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        family: TaskFamily,
        task: np.ndarray | None = None,
        reward_kind: str = "dense",
        render_mode: str | None = None,
    ) -> None:
        """Wrap ``family``.

        Args:
            family: the task family to expose.
            task: ``[task_dim]`` fixed task, or None to sample one per episode.
            reward_kind: one of ``family.reward_kinds``.
            render_mode: must be None (no rendering is implemented).

        Raises:
            ValueError: on an unknown reward kind, a render mode, or a wrongly shaped task.
        """
        family.check_reward_kind(reward_kind)
        if render_mode is not None:
            raise ValueError(f"FamilyEnv does not render; render_mode must be None, got {render_mode!r}")
        self.family = family
        self.reward_kind = reward_kind
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(family.obs_dim,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(family.action_dim,), dtype=np.float32)
        self._env: BatchedEnv = family.make_env(1)
        self._task: np.ndarray | None = None
        self._task_fixed = False
        if task is not None:
            self.set_task(task)

    def set_task(self, task: np.ndarray) -> None:
        """Fix the task of the following episodes (takes effect at the next :meth:`reset`).

        Args:
            task: ``[task_dim]`` task parameter vector.
        """
        task = np.asarray(task, dtype=np.float64)
        if task.shape != (self.family.task_dim,):
            raise ValueError(f"task must have shape ({self.family.task_dim},), got {task.shape}")
        self._task = task.copy()
        self._task_fixed = True

    def get_task(self) -> np.ndarray | None:
        """``[task_dim]`` float64 copy of the current task (None before the first reset if none was set)."""
        return None if self._task is None else self._task.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: seeds ``self.np_random`` (Gymnasium contract).
            options: may contain ``"task"``, a ``[task_dim]`` task to fix (as :meth:`set_task`).

        Returns:
            ``([obs_dim] float32 observation, {"task": [task_dim]})``.
        """
        super().reset(seed=seed)
        if options is not None and options.get("task") is not None:
            self.set_task(options["task"])
        if not self._task_fixed:
            train = self.family.sample_tasks(self.np_random).train
            self._task = np.asarray(train[int(self.np_random.integers(len(train)))], dtype=np.float64)
        assert self._task is not None
        obs = self._env.reset(self._task[None], self.np_random)
        return obs[0].astype(np.float32), {"task": self._task.copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Advance the episode by one step.

        Args:
            action: ``[action_dim]`` normalised action (clipped to ``[-1, 1]``).

        Returns:
            ``(obs [obs_dim] float32, reward of reward_kind, terminated, truncated, info)``.
        """
        action = np.asarray(action, dtype=np.float32).reshape(1, self.family.action_dim)
        result = self._env.step(action)
        info: dict[str, Any] = {f"reward_{kind}": float(r[0]) for kind, r in result.rewards.items()}
        info["success"] = bool(result.success[0])
        info["task"] = None if self._task is None else self._task.copy()
        return (
            result.next_obs[0].astype(np.float32),
            float(result.rewards[self.reward_kind][0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            info,
        )
