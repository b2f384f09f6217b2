"""The task-family interface every environment of the library implements.

A *task family* is a distribution over tasks that share observation and action spaces and differ in a
task parameter vector (a goal, a target velocity, body parameters, ...). Everything a meta-RL algorithm or a
relabeling strategy needs from an environment goes through this interface:

* :meth:`TaskFamily.sample_tasks` draws a seeded train/test split of task parameter vectors;
* :meth:`TaskFamily.make_env` builds a :class:`BatchedEnv` that steps ``n`` episodes at once, each under its own task;
* :meth:`TaskFamily.reward` is the reward as a *pure*, vectorised function of ``(task, obs, action, next_obs)``.
  The batched env's ``step`` calls this very function, so relabeling never needs an env instance;
* :meth:`TaskFamily.hindsight_task` maps an achieved transition to the task it solved (for hindsight relabeling);
  :meth:`TaskFamily.hindsight_goal` does the same given the task the transition was collected under, which is all a
  family whose tasks also vary the dynamics can do (the goal changes, the dynamics stay the transition's own);
* :meth:`TaskFamily.success` says whether a transition is inside the task's success region;
* :meth:`TaskFamily.episode_success` says whether an episode solved its task, from its per-step successes;
* :meth:`TaskFamily.terminated` is the env's termination as a pure function of the transition, where one exists.

What a family really provides beyond the abstract methods is declared in :attr:`TaskFamily.capabilities`, a subset
of :data:`CAPABILITIES` (``tests/test_family_contract.py`` checks every declaration of every registered family):
a family without ``"hindsight_task"`` raises ``NotImplementedError`` from :meth:`~TaskFamily.hindsight_task`, one
without ``"hindsight_goal"`` from :meth:`~TaskFamily.hindsight_goal`, one without ``"termination_fn"`` from
:meth:`~TaskFamily.terminated`. Declaring ``"hindsight_task"`` implies ``"hindsight_goal"`` (the whole task is the
goal; :meth:`TaskFamily.__init_subclass__` adds it).

Tasks are plain ``float64`` arrays ``[n, task_dim]``; observations and actions are ``float32`` arrays. Actions are
always normalised to ``[-1, 1]`` per dimension; the env scales them to its physical range.
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

REWARD_KINDS: tuple[str, ...] = ("dense", "sparse")
"""Reward variants a family may provide. ``dense`` is the shaped reward, ``sparse`` the goal-only reward."""

CAPABILITIES: dict[str, str] = {
    "hindsight_task": "``hindsight_task`` maps an achieved transition to the task it solved",
    "hindsight_goal": (
        "``hindsight_goal`` maps an achieved transition and the task it was collected under to the task with the goal "
        "it reached and the rest (the dynamics) unchanged"
    ),
    "termination_fn": "a pure ``terminated(tasks, obs, action, next_obs)`` that equals the env's own termination",
    "reward_fn": "the pure ``reward`` function; every family has it",
}
"""Capability name -> one-line meaning; :attr:`TaskFamily.capabilities` is a subset of these names."""


@dataclass(frozen=True)
class TaskSplit:
    """A train/test split of task parameter vectors.

    Attributes:
        train: ``[n_train, task_dim]`` meta-training tasks.
        test: ``[n_test, task_dim]`` held-out meta-test tasks (disjoint from ``train``).
    """

    train: np.ndarray
    test: np.ndarray


@dataclass(frozen=True)
class StepResult:
    """What :meth:`BatchedEnv.step` returns for ``n`` parallel episodes.

    Attributes:
        next_obs: ``[n, obs_dim]`` float32 observation after the step.
        rewards: reward kind (``"dense"``, ``"sparse"``) -> ``[n]`` float32 reward of this step under the
            episode's own task, computed by :meth:`TaskFamily.reward`.
        terminated: ``[n]`` bool, the MDP reached a terminal state (bootstrapping stops).
        truncated: ``[n]`` bool, the episode was cut by the horizon (bootstrapping continues).
        success: ``[n]`` bool, the step's next state lies in the task's success region.
    """

    next_obs: np.ndarray
    rewards: dict[str, np.ndarray]
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray


class BatchedEnv(ABC):
    """``n`` episodes stepped together, each under its own task.

    All episodes start together in :meth:`reset` and are truncated together at the family's horizon. An episode that
    terminates early keeps returning ``terminated=True``; the collector masks its later steps.
    """

    n: int

    @abstractmethod
    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start ``n`` new episodes.

        Args:
            tasks: ``[n, task_dim]`` task of each episode.
            rng: generator for any randomness of the initial state.

        Returns:
            ``[n, obs_dim]`` float32 initial observations.
        """

    @abstractmethod
    def step(self, action: np.ndarray) -> StepResult:
        """Advance every episode by one step.

        Args:
            action: ``[n, action_dim]`` normalised actions in ``[-1, 1]`` (values outside are clipped).
        """


class TaskFamily(ABC):
    """A distribution over tasks plus the pure functions that define them. See the module docstring."""

    name: ClassVar[str]
    obs_dim: int
    action_dim: int
    task_dim: int
    horizon: int
    reward_kinds: tuple[str, ...] = REWARD_KINDS
    default_n_train: int
    default_n_test: int
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn"})
    """What the family really provides, a subset of :data:`CAPABILITIES` (``"reward_fn"`` always)."""

    def __init_subclass__(cls, **kwargs: object) -> None:
        """A family that declares ``"hindsight_task"`` also has ``"hindsight_goal"`` (the default implementation)."""
        super().__init_subclass__(**kwargs)
        if "hindsight_task" in cls.capabilities:
            cls.capabilities = cls.capabilities | {"hindsight_goal"}

    @abstractmethod
    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Draw a train/test split; ``None`` counts mean the paper's defaults."""

    @abstractmethod
    def make_env(self, n: int) -> BatchedEnv:
        """A batched environment of ``n`` parallel episodes."""

    @abstractmethod
    def reward(
        self,
        tasks: np.ndarray,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        kind: str = "dense",
    ) -> np.ndarray:
        """Reward of transitions under tasks, broadcasting over leading dimensions.

        Args:
            tasks: ``[..., task_dim]``.
            obs, next_obs: ``[..., obs_dim]``.
            action: ``[..., action_dim]`` normalised actions.
            kind: one of :attr:`reward_kinds`.

        Returns:
            ``[...]`` float32 rewards. Pure: no state, no RNG.
        """

    @abstractmethod
    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: whether each transition ends inside its task's success region."""

    def episode_success(self, step_success: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``[n]`` bool: whether each of ``n`` episodes solved its task, from its per-step :meth:`success`.

        Args:
            step_success: ``[n, L]`` bool, :meth:`success` of every step (False on padded steps).
            valid: ``[n, L]`` bool prefix mask of the steps that happened.

        The default, "some step entered the success region", is the goal-reaching papers' definition (HTR, DRaT).
        A family whose task is to *keep* something (a velocity, a direction, running forward) overrides it with
        :class:`~metarelabel.envs.mixins.SustainedSuccessMixin`: the per-step success held on at least
        ``success_fraction`` of the second half's steps. Any override returns False for an episode without a valid
        step, True when every step succeeded and False when none did, ignores the flags of padded steps, and
        never turns a success into a failure when more steps succeed (``tests/test_family_contract.py``). The
        table of every family is ``docs/envs.md``, "What success means".
        """
        return (np.asarray(step_success, bool) & np.asarray(valid, bool)).any(axis=-1)

    @abstractmethod
    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[..., task_dim]``: the task that each transition achieved (its success region contains ``next_obs``).

        Where a transition solves any task it solves this one. In a direction family, whose step success needs a
        minimum speed, a slower transition solves no task and this is only the direction it moved in.

        Raises:
            NotImplementedError: if the family does not declare the ``"hindsight_task"`` capability.
        """

    def hindsight_goal(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray
    ) -> np.ndarray:
        """``[..., task_dim]``: ``tasks`` (each transition's own task) with the goal replaced by the one it reached.

        What hindsight relabeling may change when the tasks also vary the dynamics: the transition happened under its
        own task's dynamics, so a relabelled task keeps them and only its goal moves to what was achieved (DRaT's HTR
        baseline, REFERENCE Part B §2.4). The default, for a family with :meth:`hindsight_task`, is that task (the
        whole task is the goal; ``tasks`` only sets the broadcast shape).
        :class:`~metarelabel.envs.mixins.HindsightGoalMixin` implements it for goal-and-dynamics families.

        Raises:
            NotImplementedError: if the family does not declare the ``"hindsight_goal"`` capability.
        """
        if "hindsight_task" not in self.capabilities:
            raise NotImplementedError(f"{self.name} has no hindsight goal: no reached state names its tasks' goals")
        hind = self.hindsight_task(obs, action, next_obs)
        lead = np.broadcast_shapes(np.shape(tasks)[:-1], hind.shape[:-1])
        return np.broadcast_to(hind, (*lead, self.task_dim)).copy()

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: whether each transition ends in a terminal state, exactly as the env's ``step`` reports it.

        Pure (no state, no RNG) and broadcasting over leading dimensions like :meth:`reward`. Only families that
        declare the ``"termination_fn"`` capability implement it.

        Raises:
            NotImplementedError: if the family has no pure termination function (this default).
        """
        raise NotImplementedError(f"{self.name} has no pure termination function")

    def __repr__(self) -> str:
        """``Name(arg=value, ...)`` for every constructor argument stored under its own name.

        Constructors that forward ``**kwargs`` to a parent contribute the parent's arguments too.
        """
        parts: list[str] = []
        seen: set[str] = set()
        for cls in type(self).__mro__:
            init = cls.__dict__.get("__init__")
            if init is None:
                continue
            params = inspect.signature(init).parameters.values()
            for p in params:
                if p.name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or p.name in seen:
                    continue
                seen.add(p.name)
                if hasattr(self, p.name):
                    parts.append(f"{p.name}={getattr(self, p.name)!r}")
            if not any(p.kind is p.VAR_KEYWORD for p in params):
                break
        return f"{type(self).__name__}({', '.join(parts)})"

    def check_reward_kind(self, kind: str) -> None:
        """Raise ``ValueError`` naming the allowed kinds if ``kind`` is not one of them."""
        if kind not in self.reward_kinds:
            raise ValueError(f"unknown reward kind {kind!r} for {self.name}; allowed: {', '.join(self.reward_kinds)}")
