"""Families on our own MJCF robots and DRaT's remaining goal-and-dynamics families: pure rewards vs the env,
Gymnasium checks, splits, exact save/restore, every randomised parameter taking effect, presets, and the wheeled
robot's differential drive."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from metarelabel import make_config, validate
from metarelabel.envs import make_family
from metarelabel.envs.humanoid import HumanoidGoalParamsSparse
from metarelabel.envs.mixins import RAND_PARAM_BASES, RandParamsMixin
from metarelabel.envs.mujoco_base import MujocoFamily
from metarelabel.envs.reacher3d import Reacher3DGoalParams
from metarelabel.envs.registry import GYM_ENVS
from metarelabel.envs.wheeled import WheeledGoal
from metarelabel.experiments.bench_envs import MUJOCO_FAMILIES
from tests.mujoco_helpers import contact_states, step_state

torch.set_num_threads(1)

PARAMS = ("reacher3d-goal-params", "humanoid-goal-params-sparse")  # families whose task includes dynamics parameters
FAMILIES = ("wheeled-goal", *PARAMS)
_BENIGN = ("infinity", "different from the unwrapped", "alternative render modes")


def _family(name: str, **params: object) -> MujocoFamily:
    fam = make_family(name, **params)
    assert isinstance(fam, MujocoFamily)
    return fam


# ----------------------------------------------------------------------------------------------- rewards


@pytest.mark.parametrize("name", FAMILIES)
def test_step_reward_equals_pure_reward(name: str) -> None:
    fam = _family(name)
    rng = np.random.default_rng(0)
    tasks = fam.sample_tasks(rng).train[:3]
    env = fam.make_env(3)
    obs = env.reset(tasks, rng)
    seen = []
    for _ in range(15):
        a = rng.uniform(-1.2, 1.2, (3, fam.action_dim)).astype(np.float32)  # beyond [-1, 1]: clipped
        res = env.step(a)
        a = np.clip(a, -1, 1)
        assert res.next_obs.dtype == np.float32 and res.next_obs.shape == (3, fam.obs_dim)
        assert set(res.rewards) == set(fam.reward_kinds)
        for kind in fam.reward_kinds:
            r = fam.reward(tasks, obs, a, res.next_obs, kind)
            assert r.dtype == np.float32
            np.testing.assert_array_equal(res.rewards[kind], r)
        np.testing.assert_array_equal(res.success, fam.success(tasks, obs, a, res.next_obs))
        np.testing.assert_array_equal(res.terminated, fam.terminated(tasks, obs, a, res.next_obs))
        seen.append((obs, a, res.next_obs))
        obs = res.next_obs
    o, a, n = (np.concatenate(x) for x in zip(*seen, strict=True))
    assert fam.reward(tasks[:, None], o[None], a[None], n[None], fam.reward_kinds[0]).shape == (3, len(o))
    if name in PARAMS:
        with pytest.raises(NotImplementedError, match="dynamics"):
            fam.hindsight_task(o, a, n)
    else:
        h = fam.hindsight_task(o, a, n)
        assert h.shape == (len(o), fam.task_dim)
        assert fam.success(h, o, a, n).all()
        sparse = fam.reward(h, o, a, n, "sparse") - fam.reward(h, o, a, n, "dense")
        assert (sparse > 0).all()  # the achieved goal earns the full sparse bonus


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


# ---------------------------------------------------------------------------------------------- gymnasium


@pytest.mark.parametrize("env_id", [i for i, (fam, _) in GYM_ENVS.items() if fam in FAMILIES])
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == make_family(GYM_ENVS[env_id][0]).horizon
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    bad = [str(w.message) for w in caught if not any(b in str(w.message) for b in _BENIGN)]
    assert not bad, bad
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs.shape == env.observation_space.shape and f"reward_{GYM_ENVS[env_id][1]}" in info
    env.close()


# ----------------------------------------------------------------------------------------------- splits


@pytest.mark.parametrize("name", FAMILIES)
def test_splits_are_seeded_and_disjoint(name: str) -> None:
    fam = _family(name)
    a, b = fam.sample_tasks(np.random.default_rng(7)), fam.sample_tasks(np.random.default_rng(7))
    np.testing.assert_array_equal(a.train, b.train)
    np.testing.assert_array_equal(a.test, b.test)
    assert a.train.shape == (fam.default_n_train, fam.task_dim) and a.test.shape == (fam.default_n_test, fam.task_dim)
    assert a.train.dtype == np.float64 and a.test.dtype == np.float64
    train_rows, test_rows = {r.tobytes() for r in a.train}, {r.tobytes() for r in a.test}
    assert len(train_rows) == len(a.train) and len(test_rows) == len(a.test) and not train_rows & test_rows
    assert not np.array_equal(a.train, fam.sample_tasks(np.random.default_rng(8)).train)
    small = fam.sample_tasks(np.random.default_rng(7), n_train=3, n_test=2)
    assert small.train.shape == (3, fam.task_dim) and small.test.shape == (2, fam.task_dim)
    if isinstance(fam, RandParamsMixin):
        u = np.concatenate([a.train, a.test])[:, fam.param_offset :]
        assert u.shape[1] == fam.n_params
        assert np.abs(u).max() <= fam.log_scale_limit and np.abs(u).max() > 0.8 * fam.log_scale_limit


# ----------------------------------------------------------------------------------------------- state


@pytest.mark.parametrize("name", FAMILIES)
def test_state_save_restore_is_exact(name: str) -> None:
    fam = _family(name, horizon=40)
    rng = np.random.default_rng(3)
    tasks = fam.sample_tasks(rng).train[:2]
    env = fam.make_env(2)
    env.reset(tasks, rng)
    for _ in range(4):
        env.step(rng.uniform(-1, 1, (2, fam.action_dim)).astype(np.float32))
    state = env.get_state()
    np.testing.assert_array_equal(env.current_observation(), state.obs)
    actions = rng.uniform(-1, 1, (6, 2, fam.action_dim)).astype(np.float32)
    first = [env.step(a) for a in actions]
    for target in (env, fam.make_env(2)):
        target.set_state(state)
        for a, ref in zip(actions, first, strict=True):
            res = target.step(a)
            np.testing.assert_array_equal(res.next_obs, ref.next_obs)
            for kind in fam.reward_kinds:
                np.testing.assert_array_equal(res.rewards[kind], ref.rewards[kind])
            np.testing.assert_array_equal(res.terminated, ref.terminated)
    clone = pickle.loads(pickle.dumps(fam))
    assert repr(clone) == repr(fam)


# ----------------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("name", PARAMS)
def test_every_randomised_parameter_takes_effect(name: str) -> None:
    import mujoco

    fam = make_family(name)
    assert isinstance(fam, RandParamsMixin)
    base = fam.base_model()
    layout = fam.param_layout()
    assert [b.field for b in layout] == [f for f in RAND_PARAM_BASES if f in fam.rand_fields]
    assert layout[-1].stop == fam.n_params == fam.task_dim - fam.param_offset
    contacts = contact_states(fam, 3, 150) if "geom_friction" in fam.rand_fields else {}
    rng = np.random.default_rng(1)
    qpos0, qvel0 = fam.initial_state(base, rng, 1)
    qvel0 = qvel0[0] + rng.normal(0.0, 1.0, base.nv)  # moving, so damping acts on every dof
    ctrl = rng.uniform(-1, 1, base.nu)
    nominal = np.zeros(fam.task_dim)
    nominal[: fam.param_offset] = fam.sample_tasks(rng).train[0, : fam.param_offset]
    base_before = {f: np.array(getattr(base, f)) for f in RAND_PARAM_BASES}
    for block in layout:
        for j, flat in enumerate(block.index):
            task = nominal.copy()
            task[fam.param_offset + block.start + j] = 3.0
            model = fam.model_for_task(task)
            field = np.asarray(getattr(model, block.field)).reshape(-1)
            expected = np.asarray(getattr(base, block.field)).reshape(-1).copy()
            expected[flat] *= block.base**3
            np.testing.assert_allclose(field, expected, rtol=1e-12)  # exactly this element changed
            qpos, qvel = contacts[int(flat) // 3] if block.field == "geom_friction" else (qpos0[0], qvel0)
            a = step_state(base, qpos, qvel, ctrl, fam.frame_skip)
            b = step_state(model, qpos, qvel, ctrl, fam.frame_skip)
            assert not np.array_equal(a, b), f"{block.field}[{flat}] has no effect"
    # the multiplied model recomputed its derived constants; the base model is untouched
    task = nominal.copy()
    task[fam.param_offset : fam.param_offset + layout[0].stop] = 2.0  # every body mass x 2.25
    model = fam.model_for_task(task)
    np.testing.assert_allclose(model.body_subtreemass, 2.25 * base.body_subtreemass, rtol=1e-12)
    stale = fam.build_model(nominal)
    stale.body_mass[:] = model.body_mass
    mujoco.mj_setConst(stale, mujoco.MjData(stale))
    np.testing.assert_allclose(stale.dof_invweight0, model.dof_invweight0, rtol=1e-12)
    assert not np.allclose(model.dof_invweight0, base.dof_invweight0)
    for f, before in base_before.items():
        np.testing.assert_array_equal(getattr(base, f), before)
    # and through the batched env: same start, same action, different next state
    env = fam.make_env(2)
    env.reset(np.stack([nominal, task]), np.random.default_rng(2))
    state = env.get_state()
    env.set_state(type(state)(**{**state.__dict__, "physics": state.physics[[0, 0]], "obs": state.obs[[0, 0]]}))
    res = env.step(np.full((2, fam.action_dim), 0.5, np.float32))
    assert not np.array_equal(res.next_obs[0], res.next_obs[1])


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
