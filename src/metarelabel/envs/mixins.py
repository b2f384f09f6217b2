"""Mixins shared by several family modules: the episode success of tracking tasks, MIER's negated joints and
rand_param_envs' randomised dynamics.

A family module never imports a sibling family module (see :mod:`metarelabel.envs`); what two families share lives
here, in :mod:`~metarelabel.envs.mujoco_base` or in :mod:`~metarelabel.envs.helpers`.

**Sustained success** (:class:`SustainedSuccessMixin`; the velocity, direction and forward-running families): an
episode succeeds when its per-step success held on at least ``success_fraction`` of the second half's steps, not
when one step entered the success region (see ``docs/envs.md``, "What success means").

**Hindsight goals** (:class:`HindsightGoalMixin`; the goal-and-dynamics families): the task's first ``goal_dim``
coordinates are a goal that a reached state names, the rest are dynamics parameters that it does not. Relabelling
moves the goal to the one reached and keeps the transition's own dynamics.

**Negated joints** (:class:`NegatedJointsMixin`, :func:`negated_joint_masks`; ``cheetah-negated-joints``,
``ant-negated-joints``): a task is a fixed sign mask over the actuators, applied to the controls.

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

Users: ``hopper-params``, ``walker2d-params`` (:mod:`~metarelabel.envs.rand_params`), ``ant-goal-params-sparse``
(:mod:`~metarelabel.envs.ant`), ``reacher3d-goal-params`` (:mod:`~metarelabel.envs.reacher3d`) and
``humanoid-goal-params-sparse`` (:mod:`~metarelabel.envs.humanoid`). None of them has a hindsight task: a transition
does not reveal the dynamics parameters that produced it. The goal families among them have a hindsight goal.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from metarelabel.envs.base import TaskFamily, TaskSplit
from metarelabel.envs.helpers import DYNAMICS_NO_HINDSIGHT, last_dim, sustained_success, task_count
from metarelabel.envs.mujoco_base import MujocoFamily, copy_model

if TYPE_CHECKING:
    import mujoco

__all__ = [
    "RAND_PARAM_BASES",
    "HindsightGoalMixin",
    "NegatedJointsMixin",
    "ParamBlock",
    "RandParamsMixin",
    "SustainedSuccessMixin",
    "apply_log_multipliers",
    "negated_joint_masks",
    "param_layout",
]

# --------------------------------------------------------------------------------------------- sustained success


class SustainedSuccessMixin(TaskFamily):
    """Episode success of a task that is *kept* (run at a velocity, in a direction): sustained, not touched once.

    :meth:`episode_success` is :func:`~metarelabel.envs.helpers.sustained_success`: at least
    :attr:`success_fraction` of the steps of the episode's second half are valid and pass the family's per-step
    :meth:`~metarelabel.envs.base.TaskFamily.success`. The family's constructor sets :attr:`success_fraction`
    (checked with :func:`~metarelabel.envs.helpers.check_fraction`). Put the mixin before the family's other bases.
    """

    success_fraction: float = 0.8
    """Least share of the second half's steps whose per-step success must hold (a constructor argument)."""

    def episode_success(self, step_success: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``[n]`` bool: the per-step success held on at least ``success_fraction`` of the second half's steps."""
        return sustained_success(step_success, valid, self.success_fraction)


# ------------------------------------------------------------------------------------------------ hindsight goals


class HindsightGoalMixin(TaskFamily):
    """Tasks ``[goal (goal_dim), dynamics ...]``: :meth:`hindsight_goal` keeps the dynamics, moves the goal.

    A family sets :attr:`goal_dim`, implements :meth:`achieved_goal` (the point its ``distance`` measures from the
    goal) and declares ``"hindsight_goal"`` in its capabilities.
    """

    goal_dim: ClassVar[int]
    """How many leading task coordinates are the goal."""

    def achieved_goal(self, next_obs: np.ndarray) -> np.ndarray:
        """``[..., goal_dim]`` float64: the goal a transition ending in ``next_obs`` reaches exactly."""
        raise NotImplementedError(f"{type(self).__name__} sets goal_dim but does not implement achieved_goal")

    def hindsight_goal(
        self, tasks: np.ndarray, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray
    ) -> np.ndarray:
        """``[..., task_dim]`` float64: ``tasks`` with ``[..., :goal_dim]`` set to :meth:`achieved_goal`."""
        tasks = last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        goal = self.achieved_goal(next_obs)
        lead = np.broadcast_shapes(tasks.shape[:-1], goal.shape[:-1])
        out = np.broadcast_to(tasks, (*lead, self.task_dim)).copy()
        out[..., : self.goal_dim] = goal
        return out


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


class NegatedJointsMixin(MujocoFamily):
    """Fixed sign-mask task sets: ``sample_tasks`` picks (seeded) subsets, ``controls`` applies the mask.

    Put it first among a family's bases; the family's constructor sets :attr:`train_masks` and :attr:`test_masks`
    (e.g. from :func:`negated_joint_masks`). No hindsight task: a mask changes the dynamics, not a goal.
    """

    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn"})
    train_masks: np.ndarray
    """``[n, action_dim]`` the train task set, in MIER's order."""
    test_masks: np.ndarray
    """``[n, action_dim]`` the test task set, in MIER's order."""

    def sample_tasks(
        self, rng: np.random.Generator, n_train: int | None = None, n_test: int | None = None
    ) -> TaskSplit:
        """All masks in MIER's order by default; fewer tasks are a sorted ``rng`` subset of them.

        Raises:
            ValueError: if more tasks are asked for than the set has.
        """
        out = []
        for masks, value, what in ((self.train_masks, n_train, "n_train"), (self.test_masks, n_test, "n_test")):
            n = task_count(value, len(masks), what)
            if n > len(masks):
                raise ValueError(f"{what} must be <= {len(masks)} (the number of such masks), got {n}")
            idx = np.arange(len(masks)) if n == len(masks) else np.sort(rng.choice(len(masks), n, replace=False))
            out.append(masks[idx].copy())
        return TaskSplit(train=out[0], test=out[1])

    def controls(self, tasks: np.ndarray, action: np.ndarray, ctrl_range: np.ndarray) -> np.ndarray:
        """The task's sign mask times the normal control (``ctrl = mask * scale(a)``; symmetric ``ctrlrange``)."""
        base = super().controls(tasks, action, ctrl_range)
        return np.asarray(tasks, dtype=np.float64) * base

    def hindsight_task(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Not defined: a negated-joint task changes the dynamics, not a goal, so no transition "achieves" one."""
        raise NotImplementedError(
            "negated-joint families vary the dynamics; there is no hindsight task (relabel with a model instead)"
        )


# --------------------------------------------------------------------------------------------- randomised dynamics

RAND_PARAM_BASES: dict[str, float] = {
    "body_mass": 1.5,
    "body_inertia": 1.5,
    "dof_damping": 1.3,
    "geom_friction": 1.5,
}
"""Model field -> base of its multiplier ``base ** U(-L, L)`` (rand_param_envs)."""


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
    capabilities: ClassVar[frozenset[str]] = frozenset({"reward_fn", "termination_fn"})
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
        tasks = last_dim(tasks, self.task_dim, "tasks").astype(np.float64)
        return tasks[..., self.param_offset : self.param_offset + self.n_params]

    def sample_params(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``[n, n_params]`` exponents ``~ U(-log_scale_limit, log_scale_limit)``."""
        return rng.uniform(-self.log_scale_limit, self.log_scale_limit, size=(n, self.n_params))

    def param_bases(self) -> np.ndarray:
        """``[n_params]`` float64 multiplier base of each exponent (1.5 or 1.3, :data:`RAND_PARAM_BASES`)."""
        bases = np.empty(self.n_params, dtype=np.float64)
        for block in self.param_layout():
            bases[block.start : block.stop] = block.base
        return bases

    def sample_shifted_params(
        self, rng: np.random.Generator, train_params: np.ndarray, n: int, shift: float = 5.0
    ) -> np.ndarray:
        """``[n, n_params]`` exponents of tasks shifted out of the train tasks' distribution (MIER's OOD rule).

        Per element, with ``m = base ** u`` the train tasks' multipliers, ``mu`` their mean and ``sd`` their
        population standard deviation: each new multiplier is ``|N(mu + shift * sd, sd)|``, returned as its exponent
        ``log(m) / log(base)``. MIER (``walker_rand_params_wrapper.py``) applies the rule to the parameter values
        ``init * m``; every element randomised here has ``init > 0``, which factors out of the mean, the deviation
        and the absolute value, so the rule on ``m`` is the same.

        Args:
            rng: generator of the normal draws.
            train_params: ``[n_train, n_params]`` exponents of the train tasks (at least 2, so ``sd > 0``).
            n: number of tasks to draw.
            shift: how many train standard deviations the new mean lies above the train mean (MIER: 5).

        Raises:
            ValueError: on fewer than 2 train tasks.
        """
        u = np.asarray(train_params, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != self.n_params or len(u) < 2:
            raise ValueError(f"train_params must have shape [n >= 2, {self.n_params}], got {u.shape}")
        bases = self.param_bases()
        m = bases**u
        mu, sd = m.mean(axis=0), m.std(axis=0)  # np.std's default ddof = 0, as the reference
        new = np.abs(rng.normal(mu + shift * sd, sd, size=(n, self.n_params)))
        return np.log(new) / np.log(bases)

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
        raise NotImplementedError(DYNAMICS_NO_HINDSIGHT)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state.pop("_param_layout", None)
        return state
