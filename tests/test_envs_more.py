"""Families on our own MJCF robots and DRaT's remaining goal-and-dynamics families: hand-computed rewards, the
reacher's goal box, the humanoid goal's termination, presets, and the wheeled robot's differential drive.

The contract every family shares (step rewards equal to the pure reward, capabilities, splits, save/restore,
Gymnasium checks) is tested once for all registered families in ``tests/test_family_contract.py``; that every
randomised parameter takes effect, in ``tests/test_envs_rand_params.py``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metarelabel import make_config, validate
from metarelabel.envs.humanoid import HumanoidGoalParamsSparse
from metarelabel.envs.reacher3d import Reacher3DGoalParams
from metarelabel.envs.wheeled import WheeledGoal
from metarelabel.experiments.bench_envs import MUJOCO_FAMILIES

torch.set_num_threads(1)

PARAMS = ("reacher3d-goal-params", "humanoid-goal-params-sparse")  # families whose task includes dynamics parameters
FAMILIES = ("wheeled-goal", *PARAMS)


# ----------------------------------------------------------------------------------------------- rewards


def test_wheeled_hand_computed_rewards() -> None:
    fam = WheeledGoal()
    nxt = np.zeros(13)
    nxt[:2] = (1.75, 0.0)
    a = np.array([0.5, -1.0])
    ctrl = 0.01 * 1.25
    east, north, o = np.array([2.0, 0.0]), np.array([0.0, 2.0]), np.zeros(13)
    assert fam.reward(east, o, a, nxt, "sparse") == pytest.approx(1 - 0.25 / 0.5 - ctrl, abs=1e-6)
    assert fam.reward(east, o, a, nxt, "dense") == pytest.approx(-0.25 - ctrl, abs=1e-6)
    assert fam.reward(north, o, a, nxt, "sparse") == pytest.approx(-ctrl, abs=1e-6)
    assert fam.success(np.array([[2.0, 0.0], [0.0, 2.0]]), nxt, np.zeros(2), nxt).tolist() == [True, False]


def test_wheeled_hindsight_goal_earns_the_sparse_bonus() -> None:
    fam = WheeledGoal()
    rng = np.random.default_rng(0)
    tasks = fam.sample_tasks(rng).train[:3]
    env = fam.make_env(3)
    obs = env.reset(tasks, rng)
    seen = []
    for _ in range(15):
        a = rng.uniform(-1, 1, (3, fam.action_dim)).astype(np.float32)
        seen.append((obs, a, env.step(a).next_obs))
        obs = seen[-1][2]
    o, a, n = (np.concatenate(x) for x in zip(*seen, strict=True))
    h = fam.hindsight_task(o, a, n)
    assert ((fam.reward(h, o, a, n, "sparse") - fam.reward(h, o, a, n, "dense")) > 0).all()  # d = 0: the full bonus


# ----------------------------------------------------------------------------------------------- goals


def test_reacher3d_goals_reachable_and_rewards() -> None:
    fam = Reacher3DGoalParams()
    split = fam.sample_tasks(np.random.default_rng(0))
    goals = np.concatenate([split.train, split.test])[:, :3]
    reach = np.linalg.norm(goals - [0.0, 0.0, 1.0], axis=-1)
    assert reach.max() < 0.85 and reach.min() > 0.15  # inside the 1 m reach of the shoulder
    env = fam.make_env(1)
    obs = env.reset(split.train[:1], np.random.default_rng(0))
    assert np.linalg.norm(obs[0, 8:11] - [1.0, 0.0, 1.0]) < 0.25  # arm straight out at qpos0
    task = np.zeros(fam.task_dim)
    task[:3] = (0.5, 0.0, 1.0)
    nxt = np.zeros(11)
    nxt[8:11] = (0.5, 0.05, 1.0)
    assert fam.reward(task, np.zeros(11), np.ones(4), nxt, "sparse") == pytest.approx(0.5, abs=1e-6)
    assert fam.reward(task, np.zeros(11), np.ones(4), nxt, "dense") == pytest.approx(-0.05, abs=1e-6)
    nxt[9] = 0.2
    assert fam.reward(task, np.zeros(11), np.ones(4), nxt, "sparse") == 0.0
    assert not fam.success(task, nxt, np.zeros(4), nxt)


def test_humanoid_goal_rewards_and_termination() -> None:
    fam = HumanoidGoalParamsSparse()
    task = np.zeros(fam.task_dim)
    task[:2] = (0.0, 1.5)
    nxt = np.zeros(378)
    nxt[0] = 1.3  # healthy torso height
    nxt[-2:] = (0.0, 1.25)
    a = np.full(17, 0.5)
    extra = -0.1 * 17 * (0.4 * 0.5) ** 2 + 5.0
    assert fam.reward(task, np.zeros(378), a, nxt, "sparse") == pytest.approx(0.5 + extra, abs=1e-5)
    assert fam.reward(task, np.zeros(378), a, nxt, "dense") == pytest.approx(-0.25 + extra, abs=1e-5)
    zero = np.zeros(fam.action_dim)
    assert fam.success(task, nxt, zero, nxt) and not fam.terminated(task, nxt, zero, nxt)
    nxt[0] = 0.8
    assert fam.terminated(task, nxt, zero, nxt)


# ----------------------------------------------------------------------------------------------- wheeled robot


def test_wheeled_differential_drive() -> None:
    fam = WheeledGoal()
    env = fam.make_env(3)
    env.reset(np.zeros((3, 2)), np.random.default_rng(0))
    start = env.get_state()
    heading0 = np.arctan2(start.obs[:, 2], start.obs[:, 3])
    actions = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0]], dtype=np.float32)
    for _ in range(10):
        res = env.step(actions)
    o = res.next_obs
    # both wheels forward: the chassis moves along its heading, hardly turning
    u0 = np.array([np.cos(heading0[0]), np.sin(heading0[0])])
    along = float((o[0, :2] - start.obs[0, :2]) @ u0)
    assert along > 0.2 and abs(float(np.arctan2(o[0, 2], o[0, 3]) - heading0[0])) < 0.02
    assert o[0, 4:6] @ u0 > 0.5 and o[0, 11] > 0 and o[0, 12] > 0
    # opposite wheels: turns in place (left forward = clockwise), the chassis stays near where it was
    for i, sign in ((1, -1.0), (2, 1.0)):
        assert np.linalg.norm(o[i, :2] - start.obs[i, :2]) < 0.05
        assert sign * o[i, 6] > 1.0
        turned = np.angle(np.exp(1j * (np.arctan2(o[i, 2], o[i, 3]) - heading0[i])))
        assert sign * turned > 0.5
    # the chassis stays upright on its wheels and caster
    assert all(abs(d.qpos[2] - 0.1) < 0.01 for d in env.datas)
    # no action: stays at rest
    env.set_state(start)
    for _ in range(20):
        res = env.step(np.zeros((3, 2), np.float32))
    np.testing.assert_allclose(res.next_obs[:, :2], start.obs[:, :2], atol=2e-3)


# ----------------------------------------------------------------------------------------------- registration


def test_presets_and_registration() -> None:
    for name in FAMILIES:
        assert name in MUJOCO_FAMILIES
        for preset in ("paper", "fast"):
            cfg = make_config(name, preset=preset)
            validate(cfg)
            assert cfg.reward.rl == "sparse" and cfg.reward.eval == "sparse"
            assert cfg.agent.use_next_obs_in_context == (name in PARAMS)
    assert make_config("wheeled-goal", preset="paper").collect.meta_batch == 16
