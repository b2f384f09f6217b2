"""Randomised-dynamics task families (rand_param_envs conventions) and DRaT's goal-and-dynamics families.

**The randomisation** (rand_param_envs ``base.py``, REFERENCE Part B §2.4 / Part C §1): every randomised element of
a model field gets its own multiplier ``base ** u`` with ``u ~ U(-L, L)`` (``L = log_scale_limit``, 3 for
Hopper/Walker):

==================  ======  ===================================================================
field               base    elements randomised here
==================  ======  ===================================================================
``body_mass``       1.5     every body with non-zero mass (the world body is left out)
``body_inertia``    1.5     every principal moment (``[nbody, 3]``) about an axis a joint turns the body about
``dof_damping``     1.3     every dof with non-zero damping (root dofs have none)
``geom_friction``   1.5     the *sliding* coefficient (column 0) of every geom that can touch the floor
==================  ======  ===================================================================

Deliberate differences from rand_param_envs, all so that every task coordinate changes the dynamics: zero elements
(the world body's mass, undamped root dofs) are not randomised (a multiplier cannot change them); principal moments
about axes no joint rotates the body about are not randomised (a planar Hopper/Walker only turns about y, so its x
and z moments never enter the dynamics); the torsional and rolling friction columns are not randomised (they take
no effect with ``condim = 3``, the models' contact dimension). See :func:`param_layout`.

**The task vector** is the concatenated exponents ``u`` (the log-multipliers in each field's base), in the order
``body_mass, body_inertia, dof_damping, geom_friction`` and, within a field, the model array's row-major order. So a
task stays a plain float64 array and ``multiplier = base ** u``. Goal families prepend the goal: ``[g_x, g_y, u...]``.

:meth:`RandParamsMixin.build_model` copies the base model, multiplies the selected elements and calls
``mj_setConst`` so derived constants (``body_subtreemass``, ``dof_invweight0``, ``actuator_acc0``, ``stat``) follow
the new parameters. Models are cached per task by :class:`~metarelabel.envs.mujoco_base.MujocoFamily`.

Families:

* ``hopper-params`` / ``walker2d-params`` (PEARL/MIER ``hopper-/walker-rand-params``): dense reward only;
* ``ant-goal-params-sparse`` (DRaT): ``ant-goal-semicircle`` plus randomised dynamics;
* ``point-robot-params`` (DRaT): a pure-numpy point robot with inertia, whose mass and damping vary (no MuJoCo).

No family here has a hindsight task: a transition does not reveal the dynamics parameters that produced it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from metarelabel.envs.ant import AntGoalSemicircle
from metarelabel.envs.base import BatchedEnv, StepResult, TaskFamily, TaskSplit
from metarelabel.envs.mujoco_base import (
    MujocoFamily,
    _check_bool,
    _check_finite,
    _check_positive_int,
    _count,
    copy_model,
)

if TYPE_CHECKING:
    import mujoco

RAND_PARAM_BASES: dict[str, float] = {
    "body_mass": 1.5,
    "body_inertia": 1.5,
    "dof_damping": 1.3,
    "geom_friction": 1.5,
}
"""Model field -> base of its multiplier ``base ** U(-L, L)`` (rand_param_envs)."""

_NO_HINDSIGHT = "randomised-dynamics families vary the dynamics; there is no hindsight task (relabel with a model)"


@dataclass(frozen=True)
class ParamBlock:
    """The randomised elements of one model field.

    Attributes:
        field: ``MjModel`` attribute name (``body_mass``, ...).
        base: multiplier base (``multiplier = base ** u``).
        index: ``[k]`` int64 flat (row-major) indices into the field's array.
        start: position of the block's first exponent in the parameter vector.
    """

    field: str
    base: float
    index: np.ndarray
    start: int

    @property
    def stop(self) -> int:
        """One past the block's last exponent in the parameter vector."""
        return self.start + len(self.index)


def param_layout(
    model: mujoco.MjModel, fields: tuple[str, ...] = tuple(RAND_PARAM_BASES), skip_geoms: tuple[str, ...] = ()
) -> tuple[ParamBlock, ...]:
    """Which elements of ``model`` a task randomises, in task-vector order (see the module docstring).

    Args:
        model: the base model.
        fields: randomised fields, a subset of :data:`RAND_PARAM_BASES` (kept in that order).
        skip_geoms: names of geoms whose friction is not randomised (geoms that can never touch anything).

    Returns:
        One block per field; the parameter vector has ``blocks[-1].stop`` entries.
    """
    import mujoco

    skip = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in skip_geoms]
    if min(skip, default=0) < 0:
        raise ValueError(f"unknown geom among {skip_geoms}")
    blocks = []
    start = 0
    for field in RAND_PARAM_BASES:
        if field not in fields:
            continue
        values = np.asarray(getattr(model, field))
        if field == "body_inertia":
            index = np.flatnonzero((values != 0.0) & _rotatable_axes(model))
        elif field == "geom_friction":
            keep = values[:, 0] != 0.0
            keep[skip] = False
            index = np.flatnonzero(keep) * values.shape[1]  # the sliding column only
        else:
            index = np.flatnonzero(values.reshape(-1) != 0.0)
        blocks.append(ParamBlock(field, RAND_PARAM_BASES[field], index.astype(np.int64), start))
        start += len(index)
    unknown = set(fields) - set(RAND_PARAM_BASES)
    if unknown:
        raise ValueError(f"unknown randomised fields {sorted(unknown)}; allowed: {', '.join(RAND_PARAM_BASES)}")
    return tuple(blocks)


def _rotatable_axes(model: mujoco.MjModel) -> np.ndarray:
    """``[nbody, 3]`` bool: some joint between the world and the body rotates it about that principal axis.

    Evaluated at ``qpos0``; a principal moment about any other axis never enters the dynamics (e.g. the x and z
    moments of a planar robot whose hinges all turn about y).
    """
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    out = np.zeros((model.nbody, 3), dtype=bool)
    for b in range(1, model.nbody):
        frame = data.ximat[b].reshape(3, 3)  # columns: the principal axes in world coordinates
        body = b
        while body > 0:
            for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
                kind = model.jnt_type[j]
                if kind in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
                    out[b] = True
                elif kind == mujoco.mjtJoint.mjJNT_HINGE:
                    out[b] |= np.abs(frame.T @ data.xaxis[j]) > 1e-9
            body = model.body_parentid[body]
    return out


def apply_log_multipliers(
    model: mujoco.MjModel, base_model: mujoco.MjModel, layout: tuple[ParamBlock, ...], u: np.ndarray
) -> None:
    """Set ``model``'s randomised elements to ``base_model``'s times ``base ** u`` and recompute derived constants.

    Args:
        model: a copy of ``base_model`` (modified in place).
        base_model: the unmodified model.
        layout: :func:`param_layout` of ``base_model``.
        u: ``[n_params]`` exponents.
    """
    import mujoco

    u = np.asarray(u, dtype=np.float64)
    for block in layout:
        target = getattr(model, block.field)
        source = np.asarray(getattr(base_model, block.field))
        target.flat[block.index] = source.flat[block.index] * block.base ** u[block.start : block.stop]
    mujoco.mj_setConst(model, mujoco.MjData(model))


class RandParamsMixin(MujocoFamily):
    """Per-task dynamics by rand_param_envs multipliers; put it first among a family's bases.

    A family declares ``n_params`` (checked against :func:`param_layout` when the model is first built, so the
    family's ``task_dim`` is known without loading MuJoCo) and ``param_offset`` (where the exponents start in the
    task vector: 0, or 2 after a goal).
    """

    dynamics_vary: ClassVar[bool] = True
    rand_fields: ClassVar[tuple[str, ...]] = tuple(RAND_PARAM_BASES)
    n_params: ClassVar[int]
    param_offset: ClassVar[int] = 0
    frictionless_geoms: ClassVar[tuple[str, ...]] = ()
    """Geoms whose friction is not randomised because they never touch anything."""
    log_scale_limit: float = 3.0

    def param_layout(self) -> tuple[ParamBlock, ...]:
        """The randomised elements of the family's base model (:func:`param_layout`), checked against ``n_params``.

        Raises:
            RuntimeError: if the model has a different number of randomised elements than declared.
        """
        layout: tuple[ParamBlock, ...] | None = self.__dict__.get("_param_layout")
        if layout is None:
            layout = param_layout(self.base_model(), self.rand_fields, self.frictionless_geoms)
            if layout[-1].stop != self.n_params:
                raise RuntimeError(f"{self.xml}: {layout[-1].stop} randomised elements != n_params {self.n_params}")
            self.__dict__["_param_layout"] = layout
        return layout

    def params(self, tasks: np.ndarray) -> np.ndarray:
        """``[..., n_params]`` float64 exponents ``u`` of tasks."""
        tasks = self._last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return tasks[..., self.param_offset : self.param_offset + self.n_params]

    def sample_params(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``[n, n_params]`` exponents ``~ U(-log_scale_limit, log_scale_limit)``."""
        return rng.uniform(-self.log_scale_limit, self.log_scale_limit, size=(n, self.n_params))

    def multipliers(self, task: np.ndarray) -> dict[str, np.ndarray]:
        """Field -> multiplier array of the field's shape (1 where not randomised) of one ``[task_dim]`` task."""
        u = self.params(np.asarray(task))
        base = self.base_model()
        out = {}
        for block in self.param_layout():
            m = np.ones_like(np.asarray(getattr(base, block.field)), dtype=np.float64)
            m.flat[block.index] = block.base ** u[block.start : block.stop]
            out[block.field] = m
        return out

    def build_model(self, task: np.ndarray) -> mujoco.MjModel:
        """Copy of the base model with the task's multipliers applied and ``mj_setConst`` recomputed."""
        base = self.base_model()
        model = copy_model(base)
        apply_log_multipliers(model, base, self.param_layout(), self.params(task))
        return model

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Not defined: the task's dynamics parameters cannot be read off a transition."""
        raise NotImplementedError(_NO_HINDSIGHT)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state.pop("_param_layout", None)
        return state


# --------------------------------------------------------------------------------------------- hopper / walker


class _PlanarParams(RandParamsMixin):
    """rand_param_envs' Hopper/Walker2d: forward running under randomised dynamics.

    Observation: ``qpos[1:]``, ``clip(qvel, -10, 10)`` (rand_param_envs), then the torso x ``qpos[0]`` (last), which
    the reward needs and the reference read from the simulator. Reward (``dense``): ``(x' - x) / dt + 1 - 1e-3
    ||a||^2``. ``frame_skip = 4`` for both robots (rand_param_envs' ``RandomEnv`` hard-codes it), ``dt = 0.008``.
    Initial state ``qpos0 + U(-5e-3, 5e-3)``, ``qvel = U(-5e-3, 5e-3)``. Success: ``v_x > success_speed``.
    """

    frame_skip: ClassVar[int] = 4
    timestep: ClassVar[float] = 0.002
    reset_noise_qpos: ClassVar[float] = 5e-3
    reset_noise_qvel: ClassVar[float] = 5e-3
    qvel_noise: ClassVar[Literal["normal", "uniform"]] = "uniform"
    reward_kinds: tuple[str, ...] = ("dense",)
    default_n_train: int = 40
    default_n_test: int = 10
    nq: ClassVar[int]

    def __init__(
        self,
        *,
        log_scale_limit: float = 3.0,
        ctrl_cost_weight: float = 1e-3,
        alive_bonus: float = 1.0,
        terminate_when_unhealthy: bool = True,
        success_speed: float = 1.0,
        horizon: int = 200,
    ) -> None:
        """Build the family.

        Args:
            log_scale_limit: ``L`` of the multipliers ``base ** U(-L, L)`` (rand_param_envs/PEARL: 3).
            ctrl_cost_weight: weight of ``||a||^2`` (1e-3).
            alive_bonus: per-step bonus (1).
            terminate_when_unhealthy: end episodes on an unhealthy state (rand_param_envs/Gymnasium: True).
            success_speed: forward speed (m/s) above which a step counts as a success.
            horizon: episode length (PEARL: 200).
        """
        self.log_scale_limit = _check_finite(log_scale_limit, "log_scale_limit", non_negative=True)
        self.ctrl_cost_weight = _check_finite(ctrl_cost_weight, "ctrl_cost_weight", non_negative=True)
        self.alive_bonus = _check_finite(alive_bonus, "alive_bonus")
        self.terminate_when_unhealthy = _check_bool(terminate_when_unhealthy, "terminate_when_unhealthy")
        self.success_speed = _check_finite(success_speed, "success_speed")
        self.horizon = _check_positive_int(horizon, "horizon")

    def refresh(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Nothing: the observation reads ``qpos`` and ``qvel`` only."""

    def observe(self, model: mujoco.MjModel, data: mujoco.MjData, out: np.ndarray) -> None:
        """``[qpos[1:], clip(qvel, -10, 10), qpos[0]]``."""
        nq = self.nq
        out[: nq - 1] = data.qpos[1:]
        out[nq - 1 : 2 * nq - 1] = np.clip(data.qvel, -10.0, 10.0)
        out[-1] = data.qpos[0]

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """``n_train + n_test`` exponent vectors ``~ U(-L, L)`` (40 / 10 by default), train first."""
        n_tr = _count(n_train, self.default_n_train, "n_train")
        n_te = _count(n_test, self.default_n_test, "n_test")
        u = self.sample_params(rng, n_tr + n_te)
        return TaskSplit(train=u[:n_tr].copy(), test=u[n_tr:].copy())

    def forward_velocity(self, obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 ``(x' - x) / dt`` from the last observation entry."""
        obs = self._last_dim(obs, self.obs_dim, "obs").astype(np.float64)
        next_obs = self._last_dim(next_obs, self.obs_dim, "next_obs").astype(np.float64)
        return (next_obs[..., -1] - obs[..., -1]) / self.dt

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``[...]`` float32 ``v_x + alive_bonus - ctrl_cost_weight ||a||^2`` (the task only shapes the dynamics)."""
        self.check_reward_kind(kind)
        tasks, obs, action, next_obs = self._check_transition(tasks, obs, action, next_obs)
        r = self.forward_velocity(obs, next_obs) + self.alive_bonus - self.ctrl_cost_weight * np.square(action).sum(-1)
        return np.broadcast_to(r, np.broadcast_shapes(r.shape, tasks.shape[:-1])).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``v_x > success_speed``."""
        tasks = self._last_dim(tasks, self.task_dim, "tasks")
        ok = self.forward_velocity(obs, next_obs) > self.success_speed
        return np.broadcast_to(ok, np.broadcast_shapes(ok.shape, tasks.shape[:-1])).copy()

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: the robot's health check on the observation (see the subclass)."""
        raise NotImplementedError

    def terminated(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool: unhealthy, if ``terminate_when_unhealthy`` (else never)."""
        tasks = self._last_dim(tasks, self.task_dim, "tasks")
        shape = np.broadcast_shapes(tasks.shape[:-1], np.shape(next_obs)[:-1])
        if not self.terminate_when_unhealthy:
            return np.zeros(shape, dtype=bool)
        return np.broadcast_to(~self.healthy(np.asarray(next_obs)), shape).copy()


class HopperParams(_PlanarParams):
    """PEARL/MIER ``hopper-rand-params`` on Gymnasium's ``hopper.xml`` (gear 200, RK4, ``timestep = 0.002``).

    Task: 16 exponents (4 body masses, 4 y-moments of inertia, 3 joint dampings, 5 sliding frictions incl. the
    floor's).
    Observation (12-D): ``qpos[1:]`` (5), ``clip(qvel, -10, 10)`` (6), torso x. Healthy (rand_param_envs, on the
    observation): finite, ``|qpos[2:]| < 100`` and ``|clip(qvel)| < 100`` (the reference checks the unclipped
    velocities; clipped at 10 that part never fires), height ``qpos[1] > 0.7`` and ``|qpos[2]| < 0.2``.
    See :class:`_PlanarParams` for the reward.
    """

    name: ClassVar[str] = "hopper-params"
    xml: ClassVar[str] = "hopper.xml"
    nq: ClassVar[int] = 6
    n_params: ClassVar[int] = 16
    task_dim: int = 16
    obs_dim: int = 12
    action_dim: int = 3

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool, see the class docstring."""
        s = self._last_dim(next_obs, self.obs_dim, "next_obs")
        return (
            np.isfinite(s).all(-1)
            & (np.abs(s[..., 1:-1]) < 100.0).all(-1)
            & (s[..., 0] > 0.7)
            & (np.abs(s[..., 1]) < 0.2)
        )


class Walker2dParams(_PlanarParams):
    """PEARL/MIER ``walker-rand-params`` on Gymnasium's ``walker2d.xml`` (the gym asset rand_param_envs forked: foot
    frictions 0.9 / 1.9; ``walker2d_v5.xml`` would make both 1.9), gear 100, RK4, ``timestep = 0.002``.

    Task: 28 exponents (7 body masses, 7 y-moments of inertia, 6 joint dampings, 8 sliding frictions incl. the
    floor's).
    Observation (18-D): ``qpos[1:]`` (8), ``clip(qvel, -10, 10)`` (9), torso x. Healthy (rand_param_envs): finite,
    height ``0.8 < qpos[1] < 2`` and ``-1 < qpos[2] < 1``. See :class:`_PlanarParams` for the reward.
    """

    name: ClassVar[str] = "walker2d-params"
    xml: ClassVar[str] = "walker2d.xml"
    nq: ClassVar[int] = 9
    n_params: ClassVar[int] = 28
    task_dim: int = 28
    obs_dim: int = 18
    action_dim: int = 6

    def healthy(self, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool, see the class docstring."""
        s = self._last_dim(next_obs, self.obs_dim, "next_obs")
        z, ang = s[..., 0], s[..., 1]
        return np.isfinite(s).all(-1) & (z > 0.8) & (z < 2.0) & (ang > -1.0) & (ang < 1.0)


# --------------------------------------------------------------------------------------------- ant goal + params


class AntGoalParamsSparse(RandParamsMixin, AntGoalSemicircle):
    """DRaT's ``Ant-Goal-Params-Sparse``: :class:`~metarelabel.envs.ant.AntGoalSemicircle` (goal at radius 2 on the
    upper semicircle, HTR's sparse reward ``1 - d`` inside ``success_radius`` plus control, contact and survive
    terms) under randomised dynamics.

    Task: ``[g_x, g_y, u...]`` with 70 exponents (13 body masses, 39 inertia elements, 8 joint dampings, 10 sliding
    frictions: the floor's, the torso's and the 8 leg segments'; the four ``aux_*_geom`` hip capsules lie inside the
    torso sphere and never touch the floor, so their friction is not randomised), ``u ~ U(-L, L)``.
    ``log_scale_limit`` defaults to 1 [decision]: DRaT gives none; 1 is rand_param_envs' default (its PR2), milder
    than Hopper/Walker's 3 so that the sparse goal stays reachable (not measured). Rewards
    ``sparse`` (the family's) and ``dense`` (``-d`` plus the same terms) on the goal part. No hindsight task.
    """

    name: ClassVar[str] = "ant-goal-params-sparse"
    n_params: ClassVar[int] = 70
    param_offset: ClassVar[int] = 2
    frictionless_geoms: ClassVar[tuple[str, ...]] = ("aux_1_geom", "aux_2_geom", "aux_3_geom", "aux_4_geom")
    task_dim: int = 2 + 70
    reward_kinds: tuple[str, ...] = ("sparse", "dense")

    def __init__(self, *, log_scale_limit: float = 1.0, **params: Any) -> None:
        """Build the family.

        Args:
            log_scale_limit: ``L`` of the multipliers ``base ** U(-L, L)`` (default 1, see the class docstring).
            **params: :class:`~metarelabel.envs.ant.AntGoalSemicircle` parameters (``goal_radius``,
                ``success_radius``, ``ctrl_cost_weight``, ``survive_reward``, ``terminate_when_unhealthy``,
                ``horizon``).
        """
        super().__init__(**params)
        self.log_scale_limit = _check_finite(log_scale_limit, "log_scale_limit", non_negative=True)

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 distance of the torso to the task's goal (``tasks[..., :2]``) after the step."""
        tasks = self._last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return np.linalg.norm(self.torso_xy(next_obs) - tasks[..., :2], axis=-1)

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Semicircle goals (as ``ant-goal-semicircle``, 100 / 30), then exponents ``~ U(-L, L)``, train first."""
        goals = super().sample_tasks(rng, n_train, n_test)
        n_tr, n_te = len(goals.train), len(goals.test)
        u = self.sample_params(rng, n_tr + n_te)
        return TaskSplit(
            train=np.concatenate([goals.train, u[:n_tr]], axis=1), test=np.concatenate([goals.test, u[n_tr:]], axis=1)
        )


# --------------------------------------------------------------------------------------------- point robot + params

_PR_PARAM_BASES = (1.5, 1.3)  # mass, damping: rand_param_envs' bases of body_mass and dof_damping


class PointRobotParams(TaskFamily):
    """DRaT's ``Point-Robot-Params``: a 2-D point robot with inertia whose mass and damping vary per task.

    REFERENCE Part B §2.4 leaves the robot open ("a MuJoCo point mass ... or a PEARL point robot with a random
    mass/damping scale on the action"); this is the second reading, in numpy [decision]. State and observation
    ``[x, y, v_x, v_y]``; with mass ``m = 1.5 ** u_m`` and damping ``beta = base_damping * 1.3 ** u_d``:

    ``v' = (1 - beta) v + (max_action / m) clip(a, -1, 1)``, ``p' = p + v'``.

    (``beta = 1, m = 1`` is PEARL's position-controlled robot ``p' = p + 0.1 a``.) Task: ``[g_x, g_y, u_m, u_d]``,
    goals evenly spaced on the upper half-circle of radius ``goal_radius`` and shuffled (as ``point-robot``), or all
    at ``fixed_goal`` (REFERENCE's "dense -distance to a fixed goal" reading). ``u ~ U(-L, L)``, ``L = 1`` by
    default (PR2's limit; with 3 heavy, strongly damped robots cannot reach the goal in 20 steps). Rewards on the new
    position, ``d = ||p' - g||``: ``sparse`` ``1 - d`` if ``d <= success_radius`` else 0 (HTR), ``dense`` ``-d``.
    Starts at rest at the origin; never terminates; horizon 20. No hindsight task.
    """

    name: ClassVar[str] = "point-robot-params"
    obs_dim: int = 4
    action_dim: int = 2
    task_dim: int = 4
    reward_kinds: tuple[str, ...] = ("sparse", "dense")
    default_n_train: int = 80
    default_n_test: int = 20

    def __init__(
        self,
        *,
        goal_radius: float = 1.0,
        success_radius: float = 0.2,
        fixed_goal: tuple[float, float] | None = None,
        base_damping: float = 0.5,
        max_action: float = 0.1,
        log_scale_limit: float = 1.0,
        horizon: int = 20,
    ) -> None:
        """Build the family.

        Args:
            goal_radius: radius of the goal half-circle (PEARL: 1).
            success_radius: radius of the success disk (and of the sparse reward's support; PEARL: 0.2).
            fixed_goal: if given, every task's goal (only the dynamics vary).
            base_damping: ``beta`` at ``u_d = 0`` (must keep ``beta < 2`` for all tasks: stable).
            max_action: velocity change of a full action at ``m = 1`` (PEARL's displacement: 0.1).
            log_scale_limit: ``L`` of the multipliers.
            horizon: episode length (PEARL: 20).
        """
        self.goal_radius = _check_finite(goal_radius, "goal_radius", positive=True)
        self.success_radius = _check_finite(success_radius, "success_radius", positive=True)
        self.fixed_goal = None if fixed_goal is None else tuple(_check_finite(v, "fixed_goal") for v in fixed_goal)
        if self.fixed_goal is not None and len(self.fixed_goal) != 2:
            raise ValueError(f"fixed_goal must be (x, y), got {fixed_goal!r}")
        self.base_damping = _check_finite(base_damping, "base_damping", positive=True)
        self.max_action = _check_finite(max_action, "max_action", positive=True)
        self.log_scale_limit = _check_finite(log_scale_limit, "log_scale_limit", non_negative=True)
        if self.base_damping * _PR_PARAM_BASES[1] ** self.log_scale_limit >= 2.0:
            raise ValueError("base_damping * 1.3 ** log_scale_limit must be < 2 (else the velocity diverges)")
        self.horizon = _check_positive_int(horizon, "horizon")

    def _last(self, array: np.ndarray, dim: int, name: str) -> np.ndarray:
        array = np.asarray(array, dtype=np.float64)
        if array.ndim < 1 or array.shape[-1] != dim:
            raise ValueError(f"{name} must have shape [..., {dim}], got {array.shape}")
        return array

    def mass_damping(self, tasks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``([...], [...])`` float64 mass ``1.5 ** u_m`` and damping ``base_damping * 1.3 ** u_d`` of tasks."""
        tasks = self._last(tasks, 4, "tasks")
        return _PR_PARAM_BASES[0] ** tasks[..., 2], self.base_damping * _PR_PARAM_BASES[1] ** tasks[..., 3]

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """Goals (``linspace(0, pi, n)`` on the half-circle, shuffled; or ``fixed_goal``), exponents ``U(-L, L)``."""
        n_tr = _count(n_train, self.default_n_train, "n_train")
        n_te = _count(n_test, self.default_n_test, "n_test")
        n = n_tr + n_te
        if self.fixed_goal is None:
            a = np.linspace(0.0, np.pi, n)[rng.permutation(n)]
            goals = self.goal_radius * np.stack([np.cos(a), np.sin(a)], axis=-1)
        else:
            goals = np.tile(np.asarray(self.fixed_goal, dtype=np.float64), (n, 1))
        u = rng.uniform(-self.log_scale_limit, self.log_scale_limit, size=(n, 2))
        tasks = np.concatenate([goals, u], axis=1)
        return TaskSplit(train=tasks[:n_tr].copy(), test=tasks[n_tr:].copy())

    def distance(self, tasks: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` float64 ``||p' - g||``."""
        tasks = self._last(tasks, 4, "tasks")
        next_obs = self._last(next_obs, 4, "next_obs")
        return np.linalg.norm(next_obs[..., :2] - tasks[..., :2], axis=-1)

    def reward(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, kind: str = "dense"
    ) -> np.ndarray:
        """``[...]`` float32, see the class docstring (``obs`` and ``action`` are unused)."""
        self.check_reward_kind(kind)
        d = self.distance(tasks, next_obs)
        if kind == "dense":
            return (-d).astype(np.float32)
        return np.where(d <= self.success_radius, 1.0 - d, 0.0).astype(np.float32)

    def success(self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """``[...]`` bool ``d <= success_radius``."""
        return self.distance(tasks, next_obs) <= self.success_radius

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Not defined: the task's dynamics parameters cannot be read off a transition."""
        raise NotImplementedError(_NO_HINDSIGHT)

    def make_env(self, n: int) -> PointRobotParamsEnv:
        """A batched environment of ``n`` parallel episodes."""
        return PointRobotParamsEnv(self, n)


@dataclass(frozen=True)
class PointRobotParamsState:
    """Snapshot of a :class:`PointRobotParamsEnv`: ``state`` ``[n, 4]`` float32, ``tasks`` ``[n, 4]``, ``t``."""

    state: np.ndarray
    tasks: np.ndarray
    t: int


class PointRobotParamsEnv(BatchedEnv):
    """``n`` :class:`PointRobotParams` episodes stepped together with numpy (float32 state)."""

    def __init__(self, family: PointRobotParams, n: int) -> None:
        """Build ``n`` episodes; call :meth:`reset` before stepping.

        Args:
            family: the task family.
            n: number of parallel episodes (``>= 1``).
        """
        self.family = family
        self.n = _check_positive_int(n, "n")
        self._tasks: np.ndarray | None = None
        self._state = np.zeros((self.n, 4), dtype=np.float32)
        self._gain = np.zeros((self.n, 1), dtype=np.float32)
        self._keep = np.zeros((self.n, 1), dtype=np.float32)
        self._t = 0

    @property
    def t(self) -> int:
        """Number of steps taken since the last :meth:`reset`."""
        return self._t

    def _bind(self, tasks: np.ndarray) -> np.ndarray:
        tasks = np.asarray(tasks, dtype=np.float64)
        if tasks.shape != (self.n, 4):
            raise ValueError(f"tasks must have shape ({self.n}, 4), got {tasks.shape}")
        if not np.isfinite(tasks).all():
            raise ValueError("tasks contain non-finite values")
        m, beta = self.family.mass_damping(tasks)
        self._gain = (self.family.max_action / m).astype(np.float32)[:, None]
        self._keep = (1.0 - beta).astype(np.float32)[:, None]
        self._tasks = tasks.copy()
        return tasks

    def reset(self, tasks: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start ``n`` episodes at rest at the origin; returns ``[n, 4]`` float32 observations."""
        self._bind(tasks)
        self._state = np.zeros((self.n, 4), dtype=np.float32)
        self._t = 0
        return self._state.copy()

    def step(self, action: np.ndarray) -> StepResult:
        """Advance every robot by one step (see :class:`PointRobotParams`)."""
        if self._tasks is None:
            raise RuntimeError("PointRobotParamsEnv.step called before reset()")
        fam = self.family
        if self._t >= fam.horizon:
            raise RuntimeError(f"episodes were truncated at the horizon ({fam.horizon} steps); call reset() first")
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.n, 2):
            raise ValueError(f"action must have shape ({self.n}, 2), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError("action contains non-finite values")
        action = np.clip(action, -1.0, 1.0)
        obs = self._state
        v = self._keep * obs[:, 2:] + self._gain * action
        next_obs = np.concatenate([obs[:, :2] + v, v], axis=1).astype(np.float32)
        rewards = {kind: fam.reward(self._tasks, obs, action, next_obs, kind) for kind in fam.reward_kinds}
        success = fam.success(self._tasks, obs, action, next_obs)
        self._state = next_obs
        self._t += 1
        return StepResult(
            next_obs=next_obs.copy(),
            rewards=rewards,
            terminated=np.zeros(self.n, dtype=bool),
            truncated=np.full(self.n, self._t >= fam.horizon, dtype=bool),
            success=success,
        )

    def get_state(self) -> PointRobotParamsState:
        """Exact snapshot (see :class:`PointRobotParamsState`)."""
        if self._tasks is None:
            raise RuntimeError("PointRobotParamsEnv.get_state called before reset()")
        return PointRobotParamsState(state=self._state.copy(), tasks=self._tasks.copy(), t=self._t)

    def set_state(self, state: PointRobotParamsState) -> np.ndarray:
        """Restore a :meth:`get_state` snapshot; returns the ``[n, 4]`` float32 observations."""
        self._bind(state.tasks)
        s = np.asarray(state.state, dtype=np.float32)
        if s.shape != (self.n, 4):
            raise ValueError(f"state.state must have shape ({self.n}, 4), got {s.shape}")
        self._state = s.copy()
        self._t = int(state.t)
        return self._state.copy()


__all__ = [
    "RAND_PARAM_BASES",
    "AntGoalParamsSparse",
    "HopperParams",
    "ParamBlock",
    "PointRobotParams",
    "PointRobotParamsEnv",
    "PointRobotParamsState",
    "RandParamsMixin",
    "Walker2dParams",
    "apply_log_multipliers",
    "param_layout",
]
