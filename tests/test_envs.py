"""Oracle tests for the point-robot task family, its batched env, the Gymnasium wrapper and the registry.

The contract every family shares (splits, step rewards equal to the pure reward, capabilities, Gymnasium checks) is
tested once for all registered families in ``tests/test_family_contract.py``.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from metarelabel.envs import (
    FAMILIES,
    FamilyEnv,
    PointRobot,
    TaskFamily,
    family_names,
    make_family,
    register_gym_envs,
)

# Warnings check_env emits for any Box(-inf, inf) observation space or for a wrapped env; not errors.
_BENIGN = ("infinity", "different from the unwrapped", "alternative render modes")


def _check_env_clean(env: gym.Env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    bad = [str(w.message) for w in caught if not any(b in str(w.message) for b in _BENIGN)]
    assert not bad, bad


def _zeros(*shape: int) -> np.ndarray:
    return np.zeros(shape, dtype=np.float32)


# ----------------------------------------------------------------------------------------------- rewards


@pytest.mark.parametrize(
    ("point", "dense", "sparse", "success"),
    [
        ((0.1, 0.0), -0.1, 0.9, True),
        ((0.0, -0.25), -0.25, 0.0, False),
        ((0.2, 0.0), -0.2, 0.8, True),  # exactly on the boundary counts as inside
        ((0.12, 0.16), -0.2, 0.8, True),  # 3-4-5 triangle: d = 0.2
        ((0.0, 0.0), 0.0, 1.0, True),
        ((3.0, 4.0), -5.0, 0.0, False),
    ],
)
def test_reward_at_hand_picked_points(point: tuple[float, float], dense: float, sparse: float, success: bool) -> None:
    fam = PointRobot()
    goal = np.zeros(2)
    next_obs = np.array(point, dtype=np.float64)  # float64 so that d = 0.2 is exact (float32(0.2) > 0.2)
    args = (goal, _zeros(2), _zeros(2), next_obs)
    r_dense = fam.reward(*args, kind="dense")
    r_sparse = fam.reward(*args, kind="sparse")
    assert r_dense.dtype == np.float32 and r_sparse.dtype == np.float32
    assert r_dense.shape == () and r_sparse.shape == ()
    assert float(r_dense) == pytest.approx(dense, abs=1e-6)
    assert float(r_sparse) == pytest.approx(sparse, abs=1e-6)
    assert bool(fam.success(*args)) is success


def test_reward_uses_next_obs_not_obs() -> None:
    fam = PointRobot()
    goal = np.array([1.0, 0.0])
    at_goal = np.array([1.0, 0.0], dtype=np.float32)
    far = np.array([-1.0, 0.0], dtype=np.float32)
    assert fam.reward(goal, far, _zeros(2), at_goal, "sparse") == np.float32(1.0)
    assert fam.reward(goal, at_goal, _zeros(2), far, "sparse") == np.float32(0.0)


def test_reward_broadcasts_over_task_and_batch_axes() -> None:
    fam = PointRobot()
    rng = np.random.default_rng(0)
    t, b = 4, 7
    tasks = rng.uniform(-1, 1, size=(t, 1, 2))
    next_obs = (tasks + rng.uniform(-0.3, 0.3, size=(t, b, 2))).astype(np.float32)
    obs, act = _zeros(t, b, 2), _zeros(t, b, 2)
    d = np.sqrt(((next_obs.astype(np.float64) - tasks) ** 2).sum(-1))  # independent oracle
    dense = fam.reward(tasks, obs, act, next_obs, "dense")
    sparse = fam.reward(tasks, obs, act, next_obs, "sparse")
    assert dense.shape == (t, b) and sparse.shape == (t, b)
    np.testing.assert_allclose(dense, -d, atol=1e-6)
    np.testing.assert_allclose(sparse, np.where(d <= 0.2, 1 - d, 0.0), atol=1e-6)
    np.testing.assert_array_equal(fam.success(tasks, obs, act, next_obs), d <= 0.2)
    assert (sparse > 0).any() and (sparse == 0).any()


def test_reward_rejects_unknown_kind_and_bad_shapes() -> None:
    fam = PointRobot()
    with pytest.raises(ValueError, match="dense, sparse"):
        fam.reward(np.zeros(2), _zeros(2), _zeros(2), _zeros(2), kind="shaped")
    with pytest.raises(ValueError, match="shape"):
        fam.reward(np.zeros(3), _zeros(2), _zeros(2), _zeros(2))


def test_hindsight_task_is_solved_by_its_transition() -> None:
    fam = PointRobot()
    rng = np.random.default_rng(1)
    obs = rng.uniform(-1, 1, size=(5, 3, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(5, 3, 2)).astype(np.float32)
    next_obs = (obs + 0.1 * act).astype(np.float32)
    goal = fam.hindsight_task(obs, act, next_obs)
    assert goal.dtype == np.float64 and goal.shape == (5, 3, 2)
    np.testing.assert_array_equal(fam.reward(goal, obs, act, next_obs, "sparse"), np.ones((5, 3), np.float32))
    np.testing.assert_array_equal(fam.reward(goal, obs, act, next_obs, "dense"), np.zeros((5, 3), np.float32))
    assert fam.success(goal, obs, act, next_obs).all()


# ------------------------------------------------------------------------------------------- batched env


def test_step_dynamics() -> None:
    fam = PointRobot()
    n = 64
    rng = np.random.default_rng(2)
    tasks = fam.sample_tasks(rng).train[rng.integers(80, size=n)]
    env = fam.make_env(n)
    obs = env.reset(tasks, rng)
    np.testing.assert_array_equal(obs, 0.0)
    for _ in range(fam.horizon):
        action = rng.uniform(-1.5, 1.5, size=(n, 2)).astype(np.float32)  # partly out of range: clipped
        res = env.step(action)
        expected = obs.astype(np.float64) + 0.1 * np.clip(action, -1, 1)
        np.testing.assert_allclose(res.next_obs, expected, atol=1e-6)
        obs = res.next_obs


def test_no_state_clipping() -> None:
    fam = PointRobot(horizon=30)
    env = fam.make_env(1)
    env.reset(np.zeros((1, 2)), np.random.default_rng(0))
    for _ in range(30):
        res = env.step(np.ones((1, 2), np.float32))
    np.testing.assert_allclose(res.next_obs, [[3.0, 3.0]], atol=1e-5)


def test_truncation_at_horizon_never_terminated() -> None:
    fam = PointRobot(horizon=5)
    env = fam.make_env(3)
    env.reset(np.zeros((3, 2)), np.random.default_rng(0))
    truncs = []
    for _ in range(5):
        res = env.step(np.zeros((3, 2), np.float32))
        assert not res.terminated.any() and res.terminated.dtype == bool
        truncs.append(res.truncated.copy())
    assert [bool(t.all()) for t in truncs] == [False] * 4 + [True]
    assert not any(t.any() for t in truncs[:-1])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((3, 2), np.float32))
    env.reset(np.zeros((3, 2)), np.random.default_rng(0))
    assert not env.step(np.zeros((3, 2), np.float32)).truncated.any()


def test_env_errors() -> None:
    env = PointRobot().make_env(2)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.reset(np.zeros((3, 2)), np.random.default_rng(0))
    env.reset(np.zeros((2, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.full((2, 2), np.nan, np.float32))


def test_dense_start_is_uniform_in_box_and_seeded() -> None:
    fam = PointRobot(dense_start=True)
    env = fam.make_env(1000)
    a = env.reset(np.zeros((1000, 2)), np.random.default_rng(3))
    b = env.reset(np.zeros((1000, 2)), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.min() >= -1 and a.max() <= 1 and a.std() > 0.5


# ----------------------------------------------------------------------------------------------- tasks


def test_goals_on_upper_semicircle_with_both_endpoints() -> None:
    fam = PointRobot()
    split = fam.sample_tasks(np.random.default_rng(0))
    assert split.train.shape == (80, 2) and split.test.shape == (20, 2)
    assert split.train.dtype == np.float64
    goals = np.concatenate([split.train, split.test])
    np.testing.assert_allclose(np.linalg.norm(goals, axis=1), 1.0, atol=1e-12)
    assert (goals[:, 1] >= -1e-12).all()
    for endpoint in ([1.0, 0.0], [-1.0, 0.0]):
        assert np.isclose(goals, endpoint, atol=1e-12).all(axis=1).sum() == 1
    angles = np.sort(np.arctan2(goals[:, 1], goals[:, 0]))
    np.testing.assert_allclose(np.diff(angles), math.pi / 99, atol=1e-9)


def test_far_goal_preset() -> None:
    far = PointRobot.far_goal()
    assert far.goal_radius == 1.5 and far.success_radius == 0.2 and far.horizon == 20
    assert PointRobot.far_goal(goal_radius=2.0, horizon=10).goal_radius == 2.0
    goals = far.sample_tasks(np.random.default_rng(0)).train
    np.testing.assert_allclose(np.linalg.norm(goals, axis=1), 1.5)


@pytest.mark.parametrize(("family", "lo", "hi"), [(PointRobot(), 1e-4, 2e-3), (PointRobot.far_goal(), 0.0, 0.0)])
def test_random_exploration_reachability(family: PointRobot, lo: float, hi: float) -> None:
    """REFERENCE §1: random 20-step episodes get a sparse reward w.p. 5.6e-4 at R=1, never at R=1.5."""
    n = 20_000
    rng = np.random.default_rng(1234)
    goals = family.sample_tasks(np.random.default_rng(0)).train
    tasks = goals[rng.integers(len(goals), size=n)]
    env = family.make_env(n)
    env.reset(tasks, rng)
    hit = np.zeros(n, dtype=bool)
    for _ in range(family.horizon):
        res = env.step(rng.uniform(-1, 1, size=(n, 2)).astype(np.float32))
        hit |= res.rewards["sparse"] > 0
    assert lo <= hit.mean() <= hi


@pytest.mark.parametrize(
    "kwargs",
    [
        {"goal_radius": 0.0},
        {"goal_radius": -1.0},
        {"success_radius": 0.0},
        {"horizon": 0},
        {"horizon": 2.5},
        {"max_action": -0.1},
        {"goal_radius": float("nan")},
    ],
)
def test_bad_constructor_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        PointRobot(**kwargs)


@pytest.mark.parametrize(("n_train", "n_test"), [(0, 20), (80, 0), (-1, 5), (3, -2)])
def test_bad_split_sizes(n_train: int, n_test: int) -> None:
    with pytest.raises(ValueError, match="n_t"):
        PointRobot().sample_tasks(np.random.default_rng(0), n_train, n_test)


def test_bad_env_size() -> None:
    with pytest.raises(ValueError, match="n must"):
        PointRobot().make_env(0)


# --------------------------------------------------------------------------------------------- gymnasium


def test_gym_make_registered_ids() -> None:
    far = gym.make("metarelabel/PointRobotFar-v0")
    far.reset(seed=0)
    assert np.linalg.norm(far.unwrapped.get_task()) == pytest.approx(1.5)
    _check_env_clean(FamilyEnv(PointRobot(), task=np.array([0.0, 1.0]), reward_kind="sparse"))
    _check_env_clean(gym.make("metarelabel/SparsePointRobot-v0"))  # with Gymnasium's wrappers


def test_register_is_idempotent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_gym_envs()
        register_gym_envs()
    assert "metarelabel/SparsePointRobot-v0" in gym.registry


def test_family_env_episode_and_info() -> None:
    env = gym.make("metarelabel/SparsePointRobot-v0")
    obs, info = env.reset(seed=3)
    np.testing.assert_array_equal(obs, [0.0, 0.0])
    assert obs.dtype == np.float32 and info["task"].shape == (2,)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert isinstance(reward, float) and reward == info["reward_sparse"]
        assert set(info) >= {"reward_dense", "reward_sparse", "success", "task"}
        assert not terminated
        if truncated:
            break
    assert steps == 20


def test_set_task_changes_the_reward() -> None:
    env = FamilyEnv(PointRobot(), task=np.array([0.1, 0.0]), reward_kind="sparse")
    env.reset(seed=0)
    _, r_near, *_ = env.step(np.array([1.0, 0.0], np.float32))  # reaches (0.1, 0) = the goal
    assert r_near == pytest.approx(1.0)
    env.set_task(np.array([-1.0, 0.0]))
    env.reset(seed=0)
    _, r_far, _, _, info = env.step(np.array([1.0, 0.0], np.float32))
    assert r_far == 0.0 and info["reward_dense"] == pytest.approx(-1.1, abs=1e-6) and not info["success"]
    np.testing.assert_array_equal(env.get_task(), [-1.0, 0.0])
    env.reset(options={"task": np.array([0.0, 0.1])})
    np.testing.assert_array_equal(env.get_task(), [0.0, 0.1])
    _, r, *_ = env.step(np.array([0.0, 1.0], np.float32))
    assert r == pytest.approx(1.0)


def test_unset_task_is_sampled_from_seed() -> None:
    env = FamilyEnv(PointRobot())
    env.reset(seed=11)
    a = env.get_task()
    env.reset(seed=11)
    np.testing.assert_array_equal(a, env.get_task())
    assert np.linalg.norm(a) == pytest.approx(1.0) and a[1] >= -1e-12


def test_family_env_bad_arguments() -> None:
    with pytest.raises(ValueError, match="reward kind"):
        FamilyEnv(PointRobot(), reward_kind="shaped")
    with pytest.raises(ValueError, match="shape"):
        FamilyEnv(PointRobot(), task=np.zeros(3))


# ---------------------------------------------------------------------------------------------- registry


def test_make_family_and_names() -> None:
    assert {"point-robot", "point-robot-far"} <= set(family_names())
    assert family_names() == sorted(family_names())
    assert set(FAMILIES) == set(family_names())
    fam = make_family("point-robot", success_radius=0.3)
    assert isinstance(fam, TaskFamily) and fam.success_radius == 0.3
    assert make_family("point-robot-far").goal_radius == 1.5


def test_make_family_unknown_name_lists_valid_names() -> None:
    with pytest.raises(ValueError, match="point-robot, point-robot-far") as err:
        make_family("point-robot-fra")
    assert "Did you mean 'point-robot-far'" in str(err.value)
    with pytest.raises(ValueError, match="valid names"):
        make_family("cheetah-vel-xyz-unknown")
