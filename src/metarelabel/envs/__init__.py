"""Task families (meta-RL environments), their batched envs, and Gymnasium wrappers.

Importing this package registers the Gymnasium ids ``metarelabel/PointRobot-v0`` (dense reward),
``metarelabel/SparsePointRobot-v0`` (sparse reward) and ``metarelabel/PointRobotFar-v0`` (sparse, far goals).
"""

from __future__ import annotations

from metarelabel.envs.base import REWARD_KINDS, BatchedEnv, StepResult, TaskFamily, TaskSplit
from metarelabel.envs.gym_env import FamilyEnv
from metarelabel.envs.point_robot import PointRobot, PointRobotEnv
from metarelabel.envs.registry import FAMILIES, family_names, make_family, make_gym_env, register_gym_envs

__all__ = [
    "FAMILIES",
    "REWARD_KINDS",
    "BatchedEnv",
    "FamilyEnv",
    "PointRobot",
    "PointRobotEnv",
    "StepResult",
    "TaskFamily",
    "TaskSplit",
    "family_names",
    "make_family",
    "make_gym_env",
    "register_gym_envs",
]

register_gym_envs()
