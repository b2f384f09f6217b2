"""Validators and pure array helpers shared by every task family (no simulator, no state).

Every family module takes its argument checks, its shape checks and the goal-reward term from here, so that each
exists once: the constructor validators (:func:`check_positive_int`, :func:`check_finite`, ...), :func:`last_dim`
(the ``[..., dim]`` shape check of tasks, observations and actions), :func:`goal_reward` (the dense/sparse goal term
of the goal families), :func:`never_terminates`, the episode-level success of tracking tasks
(:func:`sustained_success`), and small geometry (:func:`along_direction`, :func:`wrap_angle`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from metarelabel.envs.base import TaskFamily

__all__ = [
    "DYNAMICS_NO_HINDSIGHT",
    "along_direction",
    "check_bool",
    "check_finite",
    "check_fraction",
    "check_positive_float",
    "check_positive_int",
    "goal_reward",
    "last_dim",
    "never_terminates",
    "sustained_success",
    "task_count",
    "wrap_angle",
]

DYNAMICS_NO_HINDSIGHT = (
    "randomised-dynamics families vary the dynamics; there is no hindsight task (relabel with a model)"
)
"""Message of the ``NotImplementedError`` a randomised-dynamics family's ``hindsight_task`` raises."""

# ------------------------------------------------------------------------------------------------ validators


def check_positive_int(value: Any, what: str) -> int:
    """Return ``value`` as an ``int`` or raise ``ValueError`` if it is not a positive integer (bools are not)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{what} must be a positive integer, got {value!r}")
    return int(value)


def check_finite(value: Any, what: str, positive: bool = False, non_negative: bool = False) -> float:
    """Return ``value`` as a finite ``float`` or raise ``ValueError``.

    Args:
        value: the number to check (bools are rejected).
        what: its name, for the message.
        positive: also require ``value > 0``.
        non_negative: also require ``value >= 0``.
    """
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a finite number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(out):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    if positive and out <= 0.0:
        raise ValueError(f"{what} must be > 0, got {value!r}")
    if non_negative and out < 0.0:
        raise ValueError(f"{what} must be >= 0, got {value!r}")
    return out


def check_positive_float(value: Any, what: str) -> float:
    """Return ``value`` as a ``float`` or raise ``ValueError`` if it is not a finite positive number."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a finite positive number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(out) or out <= 0.0:
        raise ValueError(f"{what} must be a finite positive number, got {value!r}")
    return out


def check_fraction(value: Any, what: str) -> float:
    """Return ``value`` as a ``float`` or raise ``ValueError`` if it is not a finite number in ``(0, 1]``."""
    out = check_finite(value, what, positive=True)
    if out > 1.0:
        raise ValueError(f"{what} must be in (0, 1], got {value!r}")
    return out


def check_bool(value: Any, what: str) -> bool:
    """Return ``value`` as a ``bool`` or raise ``ValueError`` if it is not a (numpy) bool."""
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{what} must be a bool, got {value!r}")
    return bool(value)


def task_count(value: int | None, default: int, what: str) -> int:
    """A split size: ``default`` when ``value`` is None, else ``value`` checked to be a positive integer."""
    return check_positive_int(default if value is None else value, what)


def last_dim(array: Any, dim: int, name: str, dtype: Any = None) -> np.ndarray:
    """``array`` as an array (of ``dtype`` if given) whose last axis has ``dim`` entries, else ``ValueError``."""
    array = np.asarray(array, dtype=dtype)
    if array.ndim < 1 or array.shape[-1] != dim:
        raise ValueError(f"{name} must have shape [..., {dim}], got {array.shape}")
    return array


# ------------------------------------------------------------------------------------------------ rewards


def goal_reward(
    family: TaskFamily,
    kind: str,
    distance: Callable[..., np.ndarray],
    *args: Any,
    scale: float = 1.0,
    bonus: float = 1.0,
) -> np.ndarray:
    """The goal term of a goal family's reward, ``[...]`` float64 (the caller adds its other terms and casts).

    Checks ``kind`` against the family's reward kinds (before any array is looked at), computes
    ``d = distance(*args)`` and returns

    * ``dense``: ``-d``;
    * ``sparse``: ``bonus - d / scale`` where ``d <= family.success_radius``, else ``0``.

    Args:
        family: the family (its :meth:`~metarelabel.envs.base.TaskFamily.check_reward_kind` and ``success_radius``).
        kind: the reward kind.
        distance: the family's distance to the goal, e.g. ``family.distance``.
        *args: what ``distance`` takes, e.g. ``tasks, next_obs``.
        scale: divides ``d`` in the sparse term (``success_radius`` gives a term in ``[0, bonus]``).
        bonus: the sparse reward at the goal itself.

    Raises:
        ValueError: on an unknown reward kind.
    """
    family.check_reward_kind(kind)
    d = distance(*args)
    if kind == "dense":
        return -d
    return np.where(d <= family.success_radius, bonus - d / scale, 0.0)  # type: ignore[attr-defined]


def never_terminates(tasks: Any, next_obs: Any, task_dim: int) -> np.ndarray:
    """``[...]`` all-False bool termination of a family that never terminates (broadcast of the leading dims)."""
    tasks = last_dim(tasks, task_dim, "tasks")
    return np.zeros(np.broadcast_shapes(tasks.shape[:-1], np.shape(next_obs)[:-1]), dtype=bool)


# ------------------------------------------------------------------------------------------------ episodes


def sustained_success(step_success: Any, valid: Any, fraction: float) -> np.ndarray:
    """``[n]`` bool: the episode kept its per-step success over the second half of its ``L`` steps.

    The second half is steps ``t >= L // 2`` of the ``[n, L]`` arrays (``L`` is the horizon: rollouts pad every
    episode to it). An episode succeeds when at least ``fraction`` of those ``L - L // 2`` steps are valid and
    successful. Steps after an early termination count as failed, so an episode that terminated before half the
    horizon always fails, and one that terminated later fails unless its successful steps still reach
    ``fraction`` of the window.

    Args:
        step_success: ``[n, L]`` bool per-step success (:meth:`~metarelabel.envs.base.TaskFamily.success`).
        valid: ``[n, L]`` bool prefix mask of the steps that happened.
        fraction: least share of the second half's steps that must succeed, in ``(0, 1]``.

    Raises:
        ValueError: if the arrays are not ``[n, L]`` of one shape.
    """
    step_success, valid = np.asarray(step_success, bool), np.asarray(valid, bool)
    if step_success.ndim != 2 or step_success.shape != valid.shape:
        raise ValueError(f"step_success and valid must be [n, L] of one shape, got {step_success.shape}, {valid.shape}")
    length = step_success.shape[1]
    window = length - length // 2
    hits = (step_success & valid)[:, length // 2 :].sum(axis=1)
    # at least ceil(fraction * window) steps (the tolerance keeps 0.8 * 100 at 80, not 81 by rounding)
    need = max(1, math.ceil(fraction * window - 1e-9))
    return hits >= need if window > 0 else np.zeros(len(step_success), dtype=bool)


# ------------------------------------------------------------------------------------------------ geometry


def along_direction(theta: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split planar velocities ``[..., 2]`` against directions ``theta`` ``[...]``.

    Returns:
        ``(speed along (cos theta, sin theta), total speed)``, both ``[...]``.
    """
    u = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return (velocity * u).sum(-1), np.linalg.norm(velocity, axis=-1)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles in ``[0, 2 pi)``."""
    return np.mod(angle, 2.0 * np.pi)
