"""Task families (meta-RL environments), their batched envs, and Gymnasium wrappers.

Importing this package registers the Gymnasium ids of :data:`~metarelabel.envs.registry.GYM_ENVS`, e.g.
``metarelabel/PointRobot-v0`` (dense reward), ``metarelabel/SparsePointRobot-v0`` (sparse reward) and
``metarelabel/PointRobotFar-v0`` (sparse, far goals).

**Layout.** Two kinds of module live here:

* *shared modules*, which define no registered family: :mod:`~metarelabel.envs.base` (the interface and
  :data:`~metarelabel.envs.base.CAPABILITIES`), :mod:`~metarelabel.envs.helpers` (validators, shape checks, the
  goal-reward term and other pure helpers every family uses), :mod:`~metarelabel.envs.mujoco_base` (the batched
  MuJoCo base, model loading, the health check), :mod:`~metarelabel.envs.mixins` (sustained episode success,
  negated joints, randomised dynamics), :mod:`~metarelabel.envs.gym_env` (the Gymnasium wrapper),
  :mod:`~metarelabel.envs.gymnasium_family` (any Gymnasium id as a family, registered by the user);
* *family modules*: :mod:`~metarelabel.envs.point_robot`, :mod:`~metarelabel.envs.cheetah`,
  :mod:`~metarelabel.envs.ant`, :mod:`~metarelabel.envs.humanoid`, :mod:`~metarelabel.envs.rand_params`,
  :mod:`~metarelabel.envs.wheeled`, :mod:`~metarelabel.envs.reacher3d`.

The rules: a family module imports shared modules only, never a sibling family module (what two families share
goes into a shared module; a family built on another family, such as ``ant-goal-params-sparse`` on
``ant-goal-semicircle``, lives in that family's module); no module imports another module's private (``_name``)
names; :mod:`~metarelabel.envs.registry` is the one module that imports every family module.
"""

from __future__ import annotations

from metarelabel.envs.base import CAPABILITIES, REWARD_KINDS, BatchedEnv, StepResult, TaskFamily, TaskSplit
from metarelabel.envs.gym_env import FamilyEnv
from metarelabel.envs.gymnasium_family import GymTaskFamily
from metarelabel.envs.point_robot import PointRobot, PointRobotEnv
from metarelabel.envs.registry import (
    FAMILIES,
    family_names,
    make_family,
    make_gym_env,
    register_family,
    register_gym_envs,
)

__all__ = [
    "CAPABILITIES",
    "FAMILIES",
    "REWARD_KINDS",
    "BatchedEnv",
    "FamilyEnv",
    "GymTaskFamily",
    "PointRobot",
    "PointRobotEnv",
    "StepResult",
    "TaskFamily",
    "TaskSplit",
    "family_names",
    "make_family",
    "make_gym_env",
    "register_family",
    "register_gym_envs",
]

register_gym_envs()
