"""Randomised-dynamics families: every parameter takes effect, derived constants follow, pure rewards vs the env,
Gymnasium checks, splits, exact save/restore, presets, and a tiny PEARL run on hopper-params."""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from metarelabel import apply_overrides, make_config, train, validate
from metarelabel.envs import make_family
from metarelabel.envs.ant import AntGoalParamsSparse
from metarelabel.envs.mixins import RAND_PARAM_BASES, RandParamsMixin
from metarelabel.envs.rand_params import HopperParams, PointRobotParams
from metarelabel.envs.registry import GYM_ENVS
from tests.mujoco_helpers import contact_states, step_state
from tests.test_config_cli import TINY as BASE_TINY

torch.set_num_threads(1)

MUJOCO = ("hopper-params", "walker2d-params", "ant-goal-params-sparse")
FAMILIES = (*MUJOCO, "point-robot-params")
_BENIGN = ("infinity", "different from the unwrapped", "alternative render modes")


def _mj_family(name: str) -> RandParamsMixin:
    fam = make_family(name)
    assert isinstance(fam, RandParamsMixin)
    return fam


# ----------------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("name", MUJOCO)
def test_every_randomised_parameter_takes_effect(name: str) -> None:
    import mujoco

    fam = _mj_family(name)
    base = fam.base_model()
    layout = fam.param_layout()
    assert [b.field for b in layout] == list(RAND_PARAM_BASES) and layout[-1].stop == fam.n_params
    contacts = contact_states(fam, fall_flat=True)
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
            if block.field == "geom_friction":
                qpos, qvel = contacts[int(flat) // 3]  # a state in which this geom is in contact
            else:
                qpos, qvel = qpos0[0], qvel0
            a = step_state(base, qpos, qvel, ctrl, fam.frame_skip)
            b = step_state(model, qpos, qvel, ctrl, fam.frame_skip)
            assert not np.array_equal(a, b), f"{block.field}[{flat}] has no effect"
    # the multiplied model recomputed its derived constants; the base model is untouched
    task = nominal.copy()
    task[fam.param_offset : fam.param_offset + layout[0].stop] = 2.0  # every body mass x 2.25
    model = fam.model_for_task(task)
    np.testing.assert_allclose(model.body_subtreemass, 2.25 * base.body_subtreemass, rtol=1e-12)
    assert model.body_subtreemass[1] > base.body_subtreemass[1]
    stale = fam.build_model(nominal)
    stale.body_mass[:] = model.body_mass
    assert stale.body_subtreemass[1] == pytest.approx(base.body_subtreemass[1])  # without mj_setConst: stale
    mujoco.mj_setConst(stale, mujoco.MjData(stale))
    assert stale.body_subtreemass[1] == pytest.approx(model.body_subtreemass[1])
    for f, before in base_before.items():
        np.testing.assert_array_equal(getattr(base, f), before)
    # and through the batched env: same start, same action, different next state
    env = fam.make_env(2)
    tasks = np.stack([nominal, task])
    env.reset(tasks, np.random.default_rng(2))
    env.set_state(type(env.get_state())(**{**env.get_state().__dict__, "physics": env.get_state().physics[[0, 0]]}))
    res = env.step(np.full((2, fam.action_dim), 0.5, np.float32))
    assert not np.array_equal(res.next_obs[0], res.next_obs[1])
    m = fam.multipliers(task)
    np.testing.assert_allclose(m["body_mass"][1:], 2.25)
    assert m["body_mass"][0] == 1.0


def test_point_robot_params_dynamics() -> None:
    fam = PointRobotParams()
    tasks = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, 1.0, 0.0, 1.0]])
    env = fam.make_env(3)
    env.reset(tasks, np.random.default_rng(0))
    a = np.tile([[1.0, -0.5]], (3, 1)).astype(np.float32)
    r1 = env.step(a)
    r2 = env.step(a)
    np.testing.assert_allclose(r1.next_obs[0], [0.1, -0.05, 0.1, -0.05], rtol=1e-6)
    np.testing.assert_allclose(r1.next_obs[1, 2:], np.array([0.1, -0.05]) / 1.5, rtol=1e-6)  # heavier
    np.testing.assert_allclose(r2.next_obs[0, 2:], 0.5 * np.array([0.1, -0.05]) + [0.1, -0.05], rtol=1e-6)
    v2 = (1 - 0.5 * 1.3) * np.array([0.1, -0.05]) + [0.1, -0.05]  # more damping
    np.testing.assert_allclose(r2.next_obs[2, 2:], v2, rtol=1e-6)
    assert len({r.tobytes() for r in r2.next_obs}) == 3
    with pytest.raises(ValueError, match="< 2"):
        PointRobotParams(base_damping=1.9, log_scale_limit=1.0)


# ----------------------------------------------------------------------------------------------- rewards


@pytest.mark.parametrize("name", FAMILIES)
def test_step_reward_equals_pure_reward(name: str) -> None:
    fam = make_family(name)
    rng = np.random.default_rng(0)
    tasks = fam.sample_tasks(rng).train[:3]
    env = fam.make_env(3)
    obs = env.reset(tasks, rng)
    seen = []
    for _ in range(15):
        a = rng.uniform(-1.2, 1.2, (3, fam.action_dim)).astype(np.float32)
        res = env.step(a)
        a = np.clip(a, -1, 1)
        assert set(res.rewards) == set(fam.reward_kinds)
        for kind in fam.reward_kinds:
            r = fam.reward(tasks, obs, a, res.next_obs, kind)
            assert r.dtype == np.float32
            np.testing.assert_array_equal(res.rewards[kind], r)
        np.testing.assert_array_equal(res.success, fam.success(tasks, obs, a, res.next_obs))
        seen.append((obs, a, res.next_obs))
        obs = res.next_obs
    o, a, n = (np.concatenate(x) for x in zip(*seen, strict=True))
    all_r = fam.reward(tasks[:, None], o[None], a[None], n[None], fam.reward_kinds[0])
    assert all_r.shape == (3, len(o))
    with pytest.raises(NotImplementedError, match="dynamics"):
        fam.hindsight_task(o, a, n)


def test_hand_computed_rewards() -> None:
    hop = HopperParams()
    obs, nxt = np.zeros(12), np.zeros(12)
    nxt[-1] = 0.008 * 2.0  # 2 m/s over dt = 0.008
    assert hop.reward(np.zeros(16), obs, np.full(3, 0.5), nxt) == pytest.approx(2.0 + 1.0 - 1e-3 * 0.75, abs=1e-5)
    s = np.zeros((4, 12))
    s[:, 0] = [1.2, 0.5, 1.2, 1.2]
    s[:, 1] = [0.0, 0.0, 0.3, 0.0]
    s[3, 4] = 150.0
    assert hop.terminated(np.zeros((4, 16)), s, None, s).tolist() == [False, True, True, True]
    ant = AntGoalParamsSparse()
    task = np.zeros(72)
    task[:2] = (2.0, 0.0)
    nxt = np.zeros(113)
    nxt[:2] = (1.5, 0.0)
    r = ant.reward(task, np.zeros(113), np.zeros(8), nxt, "sparse")
    assert r == pytest.approx(0.5 + 0.05, abs=1e-6)
    pr = PointRobotParams()
    assert pr.reward([0.0, 1.0, 2.0, -1.0], None, None, [0.0, 0.9, 0, 0], "sparse") == pytest.approx(0.9)
    assert pr.reward([0.0, 1.0, 2.0, -1.0], None, None, [0.0, 0.5, 0, 0], "sparse") == 0.0


# ---------------------------------------------------------------------------------------------- gymnasium


@pytest.mark.parametrize("env_id", [i for i, (fam, _) in GYM_ENVS.items() if fam in FAMILIES])
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id)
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
    fam = make_family(name)
    a, b = fam.sample_tasks(np.random.default_rng(7)), fam.sample_tasks(np.random.default_rng(7))
    np.testing.assert_array_equal(a.train, b.train)
    np.testing.assert_array_equal(a.test, b.test)
    assert a.train.shape == (fam.default_n_train, fam.task_dim) and a.test.shape == (fam.default_n_test, fam.task_dim)
    assert a.train.dtype == np.float64
    train_rows, test_rows = {r.tobytes() for r in a.train}, {r.tobytes() for r in a.test}
    assert len(train_rows) == len(a.train) and len(test_rows) == len(a.test) and not train_rows & test_rows
    assert not np.array_equal(a.train, fam.sample_tasks(np.random.default_rng(8)).train)
    off = getattr(fam, "param_offset", 2)
    u = np.concatenate([a.train, a.test])[:, off:]
    limit = fam.log_scale_limit  # type: ignore[attr-defined]
    assert np.abs(u).max() <= limit and np.abs(u).max() > 0.8 * limit
    assert (len(a.train), len(a.test)) == {"hopper-params": (40, 10), "walker2d-params": (40, 10)}.get(
        name, (len(a.train), len(a.test))
    )


# ----------------------------------------------------------------------------------------------- state


@pytest.mark.parametrize("name", FAMILIES)
def test_state_save_restore_is_exact(name: str) -> None:
    fam = make_family(name, horizon=40)
    rng = np.random.default_rng(3)
    tasks = fam.sample_tasks(rng).train[:2]
    env = fam.make_env(2)
    env.reset(tasks, rng)
    for _ in range(4):
        env.step(rng.uniform(-1, 1, (2, fam.action_dim)).astype(np.float32))
    state = env.get_state()  # type: ignore[attr-defined]
    actions = rng.uniform(-1, 1, (6, 2, fam.action_dim)).astype(np.float32)
    first = [env.step(a) for a in actions]
    for target in (env, fam.make_env(2)):
        target.set_state(state)  # type: ignore[attr-defined]
        for a, ref in zip(actions, first, strict=True):
            res = target.step(a)
            np.testing.assert_array_equal(res.next_obs, ref.next_obs)
            for kind in fam.reward_kinds:
                np.testing.assert_array_equal(res.rewards[kind], ref.rewards[kind])
            np.testing.assert_array_equal(res.terminated, ref.terminated)
    clone = pickle.loads(pickle.dumps(fam))  # per-task models and the layout are rebuilt on demand
    assert repr(clone) == repr(fam)


# ----------------------------------------------------------------------------------------------- presets and PEARL


def test_presets() -> None:
    for name in FAMILIES:
        for preset in ("paper", "fast"):
            cfg = make_config(name, preset=preset)
            validate(cfg)
            assert cfg.agent.use_next_obs_in_context
    assert make_config("point-robot-params", preset="paper").reward.rl == "sparse"
    assert make_config("ant-goal-params-sparse", preset="paper").reward.eval == "sparse"
    assert make_config("hopper-params", preset="paper").collect.num_train_steps_per_itr == 2000


# the CLI tests' tiny budget, with a horizon short enough for MuJoCo
TINY = {
    **BASE_TINY,
    "env.params.horizon": "50",
    "eval.num_steps_per_eval": "100",
    "agent.use_next_obs_in_context": "true",
}


def test_pearl_runs_end_to_end_on_hopper_params(tmp_path: Path) -> None:
    cfg = apply_overrides(make_config("hopper-params", preset="fast"), TINY)
    assert cfg.agent.use_next_obs_in_context
    res = train(cfg, run_dir=tmp_path / "run", quiet=True)
    assert (tmp_path / "run" / "config.json").exists()
    assert res.final_eval and all(np.isfinite(v) for v in res.final_eval.values() if isinstance(v, float))
