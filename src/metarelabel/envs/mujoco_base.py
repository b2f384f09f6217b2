"""Shared base of the batched MuJoCo task families (cheetah, ant, humanoid, and the randomised-dynamics ones).

A :class:`MujocoFamily` is a :class:`~metarelabel.envs.base.TaskFamily` whose dynamics are a MuJoCo model. Its
:class:`MujocoBatchedEnv` holds ``n`` ``MjData`` (one per episode) and steps them with a Python loop of
``mujoco.mj_step(model, data, nstep=frame_skip)``: one C call per episode per env step. (``mujoco.rollout`` would
move the loop into C and onto threads, but on the 2 shared cores it gains nothing measurable, and the observation
needs derived quantities ``rollout`` does not return; see ``docs/envs.md``.)

**Observations are a function of the simulator state.** After every reset, restore and step the env calls
:meth:`MujocoFamily.refresh` (``mj_forward`` and, where contact forces are observed, ``mj_rnePostConstraint``;
kinematics only where that suffices) before :meth:`MujocoFamily.observe` reads the observation. So derived
quantities (body positions, ``cfrc_ext``, ``cinert``) belong to the *current* state, not to the start of the last
substep as in Gymnasium/mujoco-py envs, and :meth:`MujocoBatchedEnv.set_state` restores exactly what a step sees.

**Rewards are pure.** :meth:`MujocoBatchedEnv.step` stores the float32 observations and calls
``family.reward(tasks, obs, action, next_obs, kind)`` on exactly those arrays, so relabeling with the same function
reproduces the env's rewards bit for bit. Everything a reward needs (torso position for velocities and goals, the
centre of mass, clipped contact forces) is therefore part of the observation.

Extension points for a subclass (a new task family):

* class attributes ``xml`` (a file in Gymnasium's MuJoCo assets, or an absolute path; or, with ``xml_string`` set to
  an MJCF string, a label for messages), ``frame_skip``,
  ``timestep`` (checked against the model), ``obs_dim``/``action_dim``/``task_dim``/``horizon``,
  ``reset_noise_qpos``/``reset_noise_qvel``/``qvel_noise`` (initial-state noise as Gymnasium's envs),
  ``uses_contact_forces`` (observation needs ``cfrc_ext``);
* :meth:`MujocoFamily.observe` (one episode's observation) and, if needed, :meth:`MujocoFamily.refresh`;
* :meth:`MujocoFamily.reward`, :meth:`~MujocoFamily.success`, :meth:`~MujocoFamily.hindsight_task`,
  :meth:`~MujocoFamily.sample_tasks` as any family, plus :meth:`MujocoFamily.terminated` (pure; default never;
  :class:`HealthyTerminationMixin` gives Gymnasium's health check). ``step`` reports exactly what ``terminated``
  returns, so every MuJoCo family has the ``"termination_fn"`` capability;
* :meth:`MujocoFamily.controls` maps normalised actions to ``data.ctrl`` (default: scale to the actuators'
  ``ctrlrange``; negated-joint families multiply by the task's sign mask here);
* **per-task dynamics**: set ``dynamics_vary = True`` and override :meth:`MujocoFamily.build_model`, which gets a
  task and returns its own ``MjModel`` (start from ``copy_model(self.base_model())``, never modify the shared base
  model in place, write e.g. ``model.body_mass[:] = ...`` and call ``mujoco.mj_setConst(model, mujoco.MjData(model))``
  so that derived constants follow). Models are cached per task (:meth:`MujocoFamily.model_for_task`); the env
  keeps one ``MjData`` per distinct model and rebuilds it only when an episode's model changes. Per-task models
  must keep the base model's sizes, ``qpos0`` and ``actuator_ctrlrange`` (initial states and the action scaling are
  computed once for the batch).

MuJoCo's warnings go to the ``metarelabel.mujoco`` logger (:func:`install_warning_handler`, installed before the
first model is compiled), so nothing is printed and no ``MUJOCO_LOG.TXT`` is written into the working directory.
``mujoco`` itself is imported lazily: building a family (for config validation, the registry, Gymnasium
registration) never loads the simulator.
"""

from __future__ import annotations

import copy
import importlib.resources
import logging
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from metarelabel.envs.base import BatchedEnv, StepResult, TaskFamily
from metarelabel.envs.helpers import check_positive_int, last_dim, never_terminates

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "HealthyTerminationMixin",
    "MujocoBatchedEnv",
    "MujocoEnvState",
    "MujocoFamily",
    "copy_model",
    "gymnasium_asset",
    "install_warning_handler",
]

logger = logging.getLogger("metarelabel.mujoco")

_MODEL_CACHE: dict[tuple[str, str], mujoco.MjModel] = {}
"""``("file", path)`` or ``("string", mjcf)`` -> the compiled model (once per process)."""


def _log_mujoco_warning(message: str) -> None:
    logger.warning("MuJoCo: %s", message.strip())


def install_warning_handler() -> None:
    """Route MuJoCo's warnings (``mju_warning``) to the ``metarelabel.mujoco`` logger (idempotent).

    Without a handler MuJoCo prints warnings and appends them to ``MUJOCO_LOG.TXT`` in the current directory. A
    handler that someone else installed is left in place.
    """
    import mujoco

    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_log_mujoco_warning)


def gymnasium_asset(name: str) -> str:
    """Absolute path of ``name`` in Gymnasium's MuJoCo assets (``gymnasium/envs/mujoco/assets``)."""
    return str(importlib.resources.files("gymnasium") / "envs" / "mujoco" / "assets" / name)


class MujocoFamily(TaskFamily):
    """A task family simulated by MuJoCo; see the module docstring for the extension points.

    Attributes:
        horizon: episode length (PEARL's ``max_path_length``: 200); episodes are truncated after it.
    """

    xml: ClassVar[str]
    """Model file: a name in Gymnasium's MuJoCo assets, or an absolute path (a label where ``xml_string`` is set)."""
    xml_string: ClassVar[str | None] = None
    """The model as an MJCF string (our own robots); None: load :attr:`xml`."""
    frame_skip: ClassVar[int]
    """Physics substeps per env step (as the Gymnasium env of the same robot)."""
    timestep: ClassVar[float]
    """The model's ``opt.timestep``; rewards use ``dt = timestep * frame_skip`` without loading the model."""
    reset_noise_qpos: ClassVar[float] = 0.1
    """Initial ``qpos = qpos0 + U(-c, c)`` with this ``c``."""
    reset_noise_qvel: ClassVar[float] = 0.1
    """Initial ``qvel = c * N(0, 1)`` (``qvel_noise="normal"``) or ``U(-c, c)`` (``"uniform"``)."""
    qvel_noise: ClassVar[Literal["normal", "uniform"]] = "normal"
    uses_contact_forces: ClassVar[bool] = False
    """Observation contains ``cfrc_ext``: :meth:`refresh` also calls ``mj_rnePostConstraint``."""
    dynamics_vary: ClassVar[bool] = False
    """Each task has its own model (:meth:`build_model`); otherwise all episodes share :meth:`base_model`."""
    model_cache_size: ClassVar[int] = 512
    """Most per-task models kept by :meth:`model_for_task` (least recently used are dropped)."""
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn"})

    horizon: int = 200

    # ------------------------------------------------------------------ models

    @property
    def dt(self) -> float:
        """Seconds per env step, ``timestep * frame_skip``."""
        return self.timestep * self.frame_skip

    def base_model(self) -> mujoco.MjModel:
        """The family's compiled model, shared by every episode (compiled once per process and file or string).

        Raises:
            RuntimeError: if the model's sizes or timestep differ from the family's declared ones.
        """
        import mujoco

        if self.xml_string is not None:
            key, where = ("string", self.xml_string), self.xml
        else:
            where = self.xml if os.path.isabs(self.xml) else gymnasium_asset(self.xml)
            key = ("file", where)
        model = _MODEL_CACHE.get(key)
        if model is None:
            install_warning_handler()
            if self.xml_string is not None:
                model = mujoco.MjModel.from_xml_string(self.xml_string)
            else:
                model = mujoco.MjModel.from_xml_path(where)
            if not math.isclose(model.opt.timestep, self.timestep):
                raise RuntimeError(f"{where}: timestep {model.opt.timestep} != declared {self.timestep}")
            if model.nu != self.action_dim:
                raise RuntimeError(f"{where}: {model.nu} actuators != action_dim {self.action_dim}")
            _MODEL_CACHE[key] = model
        return model

    def build_model(self, task: np.ndarray) -> mujoco.MjModel:
        """The model of one task (only called when ``dynamics_vary``; override it there).

        Args:
            task: ``[task_dim]`` float64 task.

        Returns:
            A model with the same sizes as :meth:`base_model` (a modified copy, never the base itself).
        """
        raise NotImplementedError(f"{type(self).__name__} sets dynamics_vary but does not override build_model()")

    def model_for_task(self, task: np.ndarray) -> mujoco.MjModel:
        """The model an episode of ``task`` runs on: :meth:`base_model`, or a cached :meth:`build_model`."""
        if not self.dynamics_vary:
            return self.base_model()
        cache: OrderedDict[bytes, mujoco.MjModel] = self.__dict__.setdefault("_task_models", OrderedDict())
        key = np.ascontiguousarray(task, dtype=np.float64).tobytes()
        model = cache.get(key)
        if model is None:
            model = self.build_model(np.asarray(task, dtype=np.float64).copy())
            cache[key] = model
            while len(cache) > self.model_cache_size:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return model

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_task_models", None)  # rebuilt on demand
        return state

    # -------------------------------------------------------------- simulation

    def initial_state(self, model: mujoco.MjModel, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Initial ``qpos`` ``[n, nq]`` and ``qvel`` ``[n, nv]``: ``qpos0`` plus noise (Gymnasium's scheme).

        Args:
            model: the model (its ``qpos0`` is the nominal pose).
            rng: generator of the noise.
            n: number of episodes.
        """
        qpos = model.qpos0[None, :] + rng.uniform(-self.reset_noise_qpos, self.reset_noise_qpos, (n, model.nq))
        if self.qvel_noise == "normal":
            qvel = self.reset_noise_qvel * rng.standard_normal((n, model.nv))
        else:
            qvel = rng.uniform(-self.reset_noise_qvel, self.reset_noise_qvel, (n, model.nv))
        return qpos, qvel

    def controls(self, tasks: np.ndarray, action: np.ndarray, ctrl_range: np.ndarray) -> np.ndarray:
        """``[n, nu]`` float64 ``data.ctrl`` of normalised actions: affine map of ``[-1, 1]`` onto ``ctrlrange``.

        Args:
            tasks: ``[n, task_dim]`` tasks (unused here; negated-joint families apply their sign mask).
            action: ``[n, action_dim]`` actions, already clipped to ``[-1, 1]``.
            ctrl_range: ``[nu, 2]`` the model's ``actuator_ctrlrange``.
        """
        low, high = ctrl_range[:, 0], ctrl_range[:, 1]
        return 0.5 * (high + low) + 0.5 * (high - low) * action.astype(np.float64)

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Recompute the derived quantities the observation reads, for the current state (after reset/step/restore).

        Default: ``mj_forward``, plus ``mj_rnePostConstraint`` when ``uses_contact_forces``.
        """
        import mujoco

        mujoco.mj_forward(model, data)
        if self.uses_contact_forces:
            mujoco.mj_rnePostConstraint(model, data)

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """Write one episode's observation into ``out`` (``[obs_dim]`` float32 view); see :meth:`refresh`."""
        raise NotImplementedError

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: the transition ends in a terminal state (pure, like :meth:`reward`). Default: never.

        :meth:`MujocoBatchedEnv.step` reports exactly this (for episodes that did not terminate before).
        """
        return never_terminates(tasks, next_obs, self.task_dim)

    def make_env(self, n: int) -> MujocoBatchedEnv:
        """A batched environment of ``n`` parallel episodes."""
        return MujocoBatchedEnv(self, n)

    # ---------------------------------------------------------------- helpers

    def check_transition(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Shape-check and convert a transition batch to float64 arrays."""
        return (
            last_dim(tasks, self.task_dim, "tasks").astype(np.float64),
            last_dim(obs, self.obs_dim, "obs").astype(np.float64),
            last_dim(action, self.action_dim, "action").astype(np.float64),
            last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64),
        )


@dataclass(frozen=True)
class MujocoEnvState:
    """Everything :meth:`MujocoBatchedEnv.set_state` needs to continue bit-identically.

    Attributes:
        physics: ``[n, state_size]`` float64 ``mj_getState(..., mjSTATE_INTEGRATION)`` of each episode (time, qpos,
            qvel, act, warm start, ctrl, applied forces, ...).
        obs: ``[n, obs_dim]`` float32 current observations.
        tasks: ``[n, task_dim]`` float64 tasks.
        t: steps taken since the reset.
        done: ``[n]`` bool, episodes that already terminated.
    """

    physics: np.ndarray
    obs: np.ndarray
    tasks: np.ndarray
    t: int
    done: np.ndarray


class MujocoBatchedEnv(BatchedEnv):
    """``n`` MuJoCo episodes of one family, each under its own task (one ``MjData`` each).

    Episodes that terminated are frozen: they are no longer simulated, return their last observation, and keep
    reporting ``terminated=True`` (the collector masks them).
    """

    def __init__(self, family: MujocoFamily, n: int) -> None:
        """Build ``n`` episodes on the family's base model; call :meth:`reset` before stepping.

        Args:
            family: the task family (dynamics, observation, rewards, horizon).
            n: number of parallel episodes (``>= 1``).
        """
        import mujoco

        self._mj = mujoco
        self.family = family
        self.n = check_positive_int(n, "n")
        base = family.base_model()
        self.models: list[mujoco.MjModel] = [base] * self.n
        self.datas: list[mujoco.MjData] = [mujoco.MjData(base) for _ in range(self.n)]
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._tasks: np.ndarray | None = None
        self._obs = np.zeros((self.n, family.obs_dim), dtype=np.float32)
        self._done = np.zeros(self.n, dtype=bool)
        self._t = 0

    @property
    def t(self) -> int:
        """Number of steps taken since the last :meth:`reset`."""
        return self._t

    @property
    def tasks(self) -> np.ndarray | None:
        """``[n, task_dim]`` copy of the current tasks (None before the first reset)."""
        return None if self._tasks is None else self._tasks.copy()

    def _check_tasks(self, tasks: np.ndarray) -> np.ndarray:
        tasks = np.asarray(tasks, dtype=np.float64)
        if tasks.shape != (self.n, self.family.task_dim):
            raise ValueError(f"tasks must have shape ({self.n}, {self.family.task_dim}), got {tasks.shape}")
        if not np.isfinite(tasks).all():
            raise ValueError("tasks contain non-finite values")
        return tasks.copy()

    def _bind_models(self, tasks: np.ndarray) -> None:
        if not self.family.dynamics_vary:
            return
        for i in range(self.n):
            model = self.family.model_for_task(tasks[i])
            if model is not self.models[i]:
                self.models[i] = model
                self.datas[i] = self._mj.MjData(model)

    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start ``n`` episodes from the family's noisy initial state.

        Args:
            tasks: ``[n, task_dim]`` task of each episode.
            rng: generator of the initial-state noise.

        Returns:
            ``[n, obs_dim]`` float32 initial observations.
        """
        mj = self._mj
        tasks = self._check_tasks(tasks)
        self._bind_models(tasks)
        qpos, qvel = self.family.initial_state(self.models[0], rng, self.n)
        for i, (model, data) in enumerate(zip(self.models, self.datas, strict=True)):
            mj.mj_resetData(model, data)
            data.qpos[:] = qpos[i]
            data.qvel[:] = qvel[i]
            self.family.refresh(model, data)
            self.family.observe(model, data, self._obs[i])
        self._tasks = tasks
        self._done[:] = False
        self._t = 0
        return self._obs.copy()

    def step(self, action: np.ndarray) -> StepResult:
        """Apply ``action`` for ``frame_skip`` substeps in every live episode.

        Args:
            action: ``[n, action_dim]`` normalised actions (clipped to ``[-1, 1]``).

        Returns:
            The step's result; ``truncated`` is True on the ``horizon``-th step, ``terminated`` per
            :meth:`MujocoFamily.terminated` (and stays True for frozen episodes).

        Raises:
            RuntimeError: before :meth:`reset` or after the horizon.
            ValueError: on a wrongly shaped or non-finite action.
        """
        if self._tasks is None:
            raise RuntimeError("MujocoBatchedEnv.step called before reset()")
        fam = self.family
        if self._t >= fam.horizon:
            raise RuntimeError(f"episodes were truncated at the horizon ({fam.horizon} steps); call reset() first")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.n, fam.action_dim):
            raise ValueError(f"action must have shape ({self.n}, {fam.action_dim}), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains non-finite values")
        action = np.clip(action, -1.0, 1.0)
        obs = self._obs
        next_obs = obs.copy()
        ctrl = fam.controls(self._tasks, action, self.models[0].actuator_ctrlrange)
        mj_step = self._mj.mj_step
        skip = fam.frame_skip
        for i in np.flatnonzero(~self._done):
            model, data = self.models[i], self.datas[i]
            data.ctrl[:] = ctrl[i]
            mj_step(model, data, nstep=skip)
            fam.refresh(model, data)
            fam.observe(model, data, next_obs[i])
        rewards = {kind: fam.reward(self._tasks, obs, action, next_obs, kind) for kind in fam.reward_kinds}
        success = fam.success(self._tasks, obs, action, next_obs)
        terminated = self._done | fam.terminated(self._tasks, obs, action, next_obs)
        self._done = terminated.copy()
        self._obs = next_obs
        self._t += 1
        return StepResult(
            next_obs=next_obs.copy(),
            rewards=rewards,
            terminated=terminated,
            truncated=np.full(self.n, self._t >= fam.horizon, dtype=bool),
            success=success,
        )

    # ---------------------------------------------------------------- state

    def get_state(self) -> MujocoEnvState:
        """Exact snapshot of every episode (see :class:`MujocoEnvState`).

        Raises:
            RuntimeError: before :meth:`reset`.
        """
        if self._tasks is None:
            raise RuntimeError("MujocoBatchedEnv.get_state called before reset()")
        mj = self._mj
        size = mj.mj_stateSize(self.models[0], self._spec)
        physics = np.empty((self.n, size), dtype=np.float64)
        for i, (model, data) in enumerate(zip(self.models, self.datas, strict=True)):
            mj.mj_getState(model, data, physics[i], self._spec)
        return MujocoEnvState(
            physics=physics, obs=self._obs.copy(), tasks=self._tasks.copy(), t=self._t, done=self._done.copy()
        )

    def set_state(self, state: MujocoEnvState) -> np.ndarray:
        """Restore a :meth:`get_state` snapshot (of an env of the same family and ``n``); stepping then continues
        bit-identically to the original.

        Args:
            state: the snapshot.

        Returns:
            ``[n, obs_dim]`` float32 observations of the restored state.

        Raises:
            ValueError: if the snapshot does not fit this env.
        """
        tasks = self._check_tasks(state.tasks)
        physics = np.asarray(state.physics, dtype=np.float64)
        self._bind_models(tasks)
        mj = self._mj
        size = mj.mj_stateSize(self.models[0], self._spec)
        if physics.shape != (self.n, size):
            raise ValueError(f"state.physics must have shape ({self.n}, {size}), got {physics.shape}")
        obs = np.asarray(state.obs, dtype=np.float32)
        if obs.shape != (self.n, self.family.obs_dim):
            raise ValueError(f"state.obs must have shape ({self.n}, {self.family.obs_dim}), got {obs.shape}")
        for i, (model, data) in enumerate(zip(self.models, self.datas, strict=True)):
            mj.mj_setState(model, data, physics[i], self._spec)
            self.family.refresh(model, data)
        self._tasks = tasks
        self._obs = obs.copy()
        self._done = np.asarray(state.done, dtype=bool).copy()
        self._t = int(state.t)
        return self._obs.copy()

    def current_observation(self) -> np.ndarray:
        """``[n, obs_dim]`` float32 observations recomputed from the simulator (equal to the stored ones)."""
        out = np.zeros((self.n, self.family.obs_dim), dtype=np.float32)
        for i, (model, data) in enumerate(zip(self.models, self.datas, strict=True)):
            self.family.observe(model, data, out[i])
        return out


def copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """An independent copy of ``model`` whose fields can be changed (for :meth:`MujocoFamily.build_model`)."""
    return copy.copy(model)


class HealthyTerminationMixin:
    """Gymnasium-style health check: a finite state whose torso height lies in ``healthy_z_range``.

    A family using it puts it before :class:`MujocoFamily` among its bases and sets ``healthy_z_index`` (where the
    torso height is in the observation), ``healthy_z_range`` and ``terminate_when_unhealthy``, or overrides
    :meth:`healthy` with its own check on the observation; episodes then terminate on the first unhealthy state (if
    enabled). The check reads ``next_obs`` only, so :meth:`terminated` is the env's termination as a pure function.
    """

    healthy_z_index: int
    healthy_z_range: tuple[float, float]
    terminate_when_unhealthy: bool
    obs_dim: int
    task_dim: int

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: finite state and torso height in :attr:`healthy_z_range`."""
        next_obs = last_dim(next_obs, self.obs_dim, "next_obs")
        z = next_obs[..., self.healthy_z_index]
        lo, hi = self.healthy_z_range
        return np.isfinite(next_obs).all(-1) & (z >= lo) & (z <= hi)

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: unhealthy, if ``terminate_when_unhealthy`` (else never)."""
        if not self.terminate_when_unhealthy:
            return never_terminates(tasks, next_obs, self.task_dim)
        tasks = last_dim(tasks, self.task_dim, "tasks")
        shape = np.broadcast_shapes(tasks.shape[:-1], np.shape(next_obs)[:-1])
        return np.broadcast_to(~self.healthy(np.asarray(next_obs)), shape).copy()
