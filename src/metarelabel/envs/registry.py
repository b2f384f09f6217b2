"""Name -> task-family registry, and the Gymnasium ids of the library's environments.

The one module that imports every family module. A new family is one entry of :data:`FAMILIES`, or, from outside
the library, one call of :func:`register_family` (see ``docs/envs.md``, "Adding a family").
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from metarelabel.envs.ant import AntDir, AntGoal, AntGoalParamsSparse, AntGoalSemicircle, AntNegatedJoints
from metarelabel.envs.base import TaskFamily
from metarelabel.envs.cheetah import HalfCheetahDir, HalfCheetahNegatedJoints, HalfCheetahVel
from metarelabel.envs.gym_env import FamilyEnv
from metarelabel.envs.humanoid import HumanoidDir, HumanoidGoalParamsSparse
from metarelabel.envs.point_robot import PointRobot
from metarelabel.envs.rand_params import HopperParams, PointRobotParams, Walker2dParams
from metarelabel.envs.reacher3d import Reacher3DGoalParams
from metarelabel.envs.wheeled import WheeledGoal
from metarelabel.plugins import load_plugins

FAMILIES: dict[str, Callable[..., TaskFamily]] = {
    "point-robot": PointRobot,
    "point-robot-far": PointRobot.far_goal,
    # MuJoCo locomotion on Gymnasium's assets (docs/envs.md)
    "cheetah-vel": HalfCheetahVel,
    "cheetah-dir": HalfCheetahDir,
    "cheetah-negated-joints": HalfCheetahNegatedJoints,
    "ant-dir": AntDir,
    "ant-goal": AntGoal,
    "ant-goal-semicircle": AntGoalSemicircle,
    "ant-negated-joints": AntNegatedJoints,
    "humanoid-dir": HumanoidDir,
    # randomised dynamics (rand_param_envs multipliers) and DRaT's goal-and-dynamics families
    "hopper-params": HopperParams,
    "walker2d-params": Walker2dParams,
    "ant-goal-params-sparse": AntGoalParamsSparse,
    "point-robot-params": PointRobotParams,
    # our own MJCF robots (docs/envs.md)
    "wheeled-goal": WheeledGoal,
    "reacher3d-goal-params": Reacher3DGoalParams,
    "humanoid-goal-params-sparse": HumanoidGoalParamsSparse,
}
"""Family name -> constructor taking the family's keyword parameters."""

GYM_ENVS: dict[str, tuple[str, str]] = {
    "metarelabel/PointRobot-v0": ("point-robot", "dense"),
    "metarelabel/SparsePointRobot-v0": ("point-robot", "sparse"),
    "metarelabel/PointRobotFar-v0": ("point-robot-far", "sparse"),
    "metarelabel/CheetahVel-v0": ("cheetah-vel", "dense"),
    "metarelabel/SparseCheetahVel-v0": ("cheetah-vel", "sparse"),
    "metarelabel/CheetahDir-v0": ("cheetah-dir", "dense"),
    "metarelabel/CheetahNegatedJoints-v0": ("cheetah-negated-joints", "dense"),
    "metarelabel/AntDir-v0": ("ant-dir", "dense"),
    "metarelabel/AntGoal-v0": ("ant-goal", "dense"),
    "metarelabel/AntGoalSemicircle-v0": ("ant-goal-semicircle", "dense"),
    "metarelabel/SparseAntGoalSemicircle-v0": ("ant-goal-semicircle", "sparse"),
    "metarelabel/AntNegatedJoints-v0": ("ant-negated-joints", "dense"),
    "metarelabel/HumanoidDir-v0": ("humanoid-dir", "dense"),
    "metarelabel/HopperParams-v0": ("hopper-params", "dense"),
    "metarelabel/Walker2dParams-v0": ("walker2d-params", "dense"),
    "metarelabel/AntGoalParamsSparse-v0": ("ant-goal-params-sparse", "sparse"),
    "metarelabel/PointRobotParams-v0": ("point-robot-params", "dense"),
    "metarelabel/SparsePointRobotParams-v0": ("point-robot-params", "sparse"),
    "metarelabel/WheeledGoal-v0": ("wheeled-goal", "dense"),
    "metarelabel/SparseWheeledGoal-v0": ("wheeled-goal", "sparse"),
    "metarelabel/Reacher3DGoalParams-v0": ("reacher3d-goal-params", "sparse"),
    "metarelabel/DenseReacher3DGoalParams-v0": ("reacher3d-goal-params", "dense"),
    "metarelabel/HumanoidGoalParamsSparse-v0": ("humanoid-goal-params-sparse", "sparse"),
}
"""Gymnasium id -> (family name, reward kind)."""


def register_family(name: str, factory: Callable[..., TaskFamily], *, replace: bool = False) -> None:
    """Add a task family to :data:`FAMILIES` at run time, so that :func:`make_family` (and configs) accept ``name``.

    :func:`metarelabel.extend.register_family` does this and gives the family its config presets too (what
    ``make_config``, ``metarelabel train --family`` and sweeps need); this one only makes it buildable.

    Args:
        name: the family's registry name (a non-empty string; by convention the family's ``name``).
        factory: the family class, or any callable taking the family's keyword parameters and returning it.
        replace: allow replacing a family registered under ``name`` before.

    Raises:
        ValueError: on an empty name, or a name already registered (unless ``replace``).
        TypeError: if ``factory`` is not callable.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"family name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise TypeError(f"factory for {name!r} must be callable, got {factory!r}")
    load_plugins()
    if name in FAMILIES and not replace:
        raise ValueError(f"task family {name!r} is already registered (pass replace=True to replace it)")
    FAMILIES[name] = factory


def family_names() -> list[str]:
    """Sorted names accepted by :func:`make_family`, installed plugins' included (``metarelabel.plugins``)."""
    load_plugins()
    return sorted(FAMILIES)


def make_family(name: str, **params: Any) -> TaskFamily:
    """Build a task family by name.

    Args:
        name: a key of :data:`FAMILIES`.
        **params: keyword parameters of the family's constructor.

    Raises:
        ValueError: if ``name`` is unknown (the message lists valid names and the closest match).
    """
    load_plugins()
    if name not in FAMILIES:
        close = difflib.get_close_matches(str(name), family_names(), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown task family {name!r}; valid names: {', '.join(family_names())}.{hint}")
    return FAMILIES[name](**params)


def make_gym_env(
    family: str,
    reward_kind: str = "dense",
    task: np.ndarray | None = None,
    render_mode: str | None = None,
    **family_params: Any,
) -> FamilyEnv:
    """Gymnasium entry point: a :class:`FamilyEnv` over ``make_family(family, **family_params)``.

    Args:
        family: family name (see :func:`family_names`).
        reward_kind: reward returned by ``step``.
        task: optional fixed ``[task_dim]`` task.
        render_mode: must be None.
        **family_params: family constructor parameters.
    """
    return FamilyEnv(make_family(family, **family_params), task=task, reward_kind=reward_kind, render_mode=render_mode)


def register_gym_envs() -> None:
    """Register the ids of :data:`GYM_ENVS` with Gymnasium (idempotent; ids already registered are kept).

    ``max_episode_steps`` is the family's default horizon; pass ``max_episode_steps`` to ``gymnasium.make``
    too when overriding ``horizon``.
    """
    for env_id, (family, reward_kind) in GYM_ENVS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=f"{__name__}:make_gym_env",
            kwargs={"family": family, "reward_kind": reward_kind},
            max_episode_steps=FAMILIES[family]().horizon,  # not make_family: no plugin loading at import time
        )
