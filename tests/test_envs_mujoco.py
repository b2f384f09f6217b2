"""MuJoCo locomotion families: pure rewards vs the env, Gymnasium checks, splits, exact save/restore, termination,
negated joints, warning routing, presets, and one PEARL run end to end on HalfCheetah-Vel."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from metarelabel import apply_overrides, make_config, train, validate
from metarelabel.envs import make_family
from metarelabel.envs.ant import AntDir, AntGoal, AntNegatedJoints
from metarelabel.envs.cheetah import CHEETAH_VEL_SPLITS, HalfCheetahNegatedJoints, HalfCheetahVel
from metarelabel.envs.humanoid import CTRL_SCALE, HumanoidDir
from metarelabel.envs.mujoco_base import MujocoBatchedEnv, MujocoFamily
from metarelabel.envs.registry import GYM_ENVS
from tests.test_config_cli import TINY as BASE_TINY

torch.set_num_threads(1)

FAMILIES = (
    "cheetah-vel",
    "cheetah-dir",
    "cheetah-negated-joints",
    "ant-dir",
    "ant-goal",
    "ant-goal-semicircle",
    "ant-negated-joints",
    "humanoid-dir",
)
TWO_TASK = ("cheetah-dir", "ant-dir")  # oyster trains and tests on the same two tasks
NO_HINDSIGHT = ("cheetah-negated-joints", "ant-negated-joints")
_BENIGN = ("infinity", "different from the unwrapped", "alternative render modes")


def _family(name: str, **params: object) -> MujocoFamily:
    fam = make_family(name, **params)
    assert isinstance(fam, MujocoFamily)
    return fam


def _rollout(fam: MujocoFamily, n: int, steps: int, seed: int = 0) -> tuple[MujocoBatchedEnv, np.ndarray, list]:
    rng = np.random.default_rng(seed)
    train_tasks = fam.sample_tasks(rng).train
    tasks = train_tasks[rng.integers(len(train_tasks), size=n)]
    env = fam.make_env(n)
    obs = env.reset(tasks, rng)
    out = []
    for _ in range(steps):
        a = rng.uniform(-1.2, 1.2, size=(n, fam.action_dim)).astype(np.float32)  # beyond [-1, 1]: clipped
        res = env.step(a)
        out.append((obs, np.clip(a, -1, 1), res))
        obs = res.next_obs
    return env, tasks, out


# ----------------------------------------------------------------------------------------------- rewards


@pytest.mark.parametrize("name", FAMILIES)
def test_step_reward_equals_pure_reward(name: str) -> None:
    fam = _family(name)
    env, tasks, out = _rollout(fam, n=3, steps=25)
    assert set(out[0][2].rewards) == set(fam.reward_kinds)
    for obs, a, res in out:
        assert res.next_obs.dtype == np.float32 and res.next_obs.shape == (3, fam.obs_dim)
        for kind in fam.reward_kinds:
            r = fam.reward(tasks, obs, a, res.next_obs, kind)
            assert r.dtype == np.float32
            np.testing.assert_array_equal(res.rewards[kind], r)
        np.testing.assert_array_equal(res.success, fam.success(tasks, obs, a, res.next_obs))
    # the stored observation is the one the simulator state gives
    np.testing.assert_array_equal(env.current_observation(), out[-1][2].next_obs)
    # rewards broadcast: every transition under every task at once (what relabeling does)
    obs = np.stack([o for o, _, _ in out]).reshape(-1, fam.obs_dim)
    act = np.stack([a for _, a, _ in out]).reshape(-1, fam.action_dim)
    nxt = np.stack([r.next_obs for _, _, r in out]).reshape(-1, fam.obs_dim)
    all_r = fam.reward(tasks[:, None, :], obs[None], act[None], nxt[None], fam.reward_kinds[0])
    assert all_r.shape == (3, obs.shape[0])
    np.testing.assert_array_equal(all_r[0], fam.reward(tasks[0], obs, act, nxt, fam.reward_kinds[0]))


@pytest.mark.parametrize("name", [n for n in FAMILIES if n not in NO_HINDSIGHT])
def test_hindsight_task_is_achieved(name: str) -> None:
    fam = _family(name)
    _, _, out = _rollout(fam, n=2, steps=20, seed=1)
    obs = np.concatenate([o for o, _, _ in out])
    act = np.concatenate([a for _, a, _ in out])
    nxt = np.concatenate([r.next_obs for _, _, r in out])
    moved = (obs != nxt).any(1)  # frozen steps after a termination did not move (the collector masks them)
    obs, act, nxt = obs[moved], act[moved], nxt[moved]
    hind = fam.hindsight_task(obs, act, nxt)
    assert hind.shape == (len(obs), fam.task_dim) and hind.dtype == np.float64
    assert fam.success(hind, obs, act, nxt).all()
    # the achieved task scores at least as well as the episode's own goal term for goal/velocity families
    if name in ("cheetah-vel", "ant-goal-semicircle"):
        tasks = fam.sample_tasks(np.random.default_rng(0)).train[:1]
        assert (fam.reward(hind, obs, act, nxt) >= fam.reward(tasks, obs, act, nxt)).all()


@pytest.mark.parametrize("name", NO_HINDSIGHT)
def test_negated_joints_have_no_hindsight_task(name: str) -> None:
    fam = _family(name)
    z = np.zeros((1, fam.obs_dim))
    with pytest.raises(NotImplementedError, match="dynamics"):
        fam.hindsight_task(z, np.zeros((1, fam.action_dim)), z)


def test_hand_computed_rewards() -> None:
    cheetah = HalfCheetahVel()
    obs, nxt = np.zeros(20), np.zeros(20)
    nxt[17] = 0.05 * 1.2  # 1.2 m/s over dt = 0.05
    a = np.full(6, 0.5)
    c = 0.05 * 6 * 0.25
    assert cheetah.reward([1.0], obs, a, nxt) == pytest.approx(-0.2 - c, abs=1e-6)
    assert cheetah.reward([1.0], obs, a, nxt, "sparse") == pytest.approx(2.0 - 0.2 - c, abs=1e-6)
    assert cheetah.reward([2.0], obs, a, nxt, "sparse") == pytest.approx(-c, abs=1e-6)
    assert cheetah.hindsight_task(obs, a, nxt)[0] == pytest.approx(1.2)

    ant = AntGoal()
    obs, nxt = np.zeros(113), np.zeros(113)
    nxt[:2] = (1.0, 2.0)
    nxt[29] = 1.0  # one clipped contact-force entry
    assert ant.reward([0.0, 0.0], obs, np.zeros(8), nxt) == pytest.approx(-3.0 - 0.5e-3, abs=1e-6)

    hum = HumanoidDir()
    obs, nxt = np.zeros(378), np.zeros(378)
    nxt[376] = 0.015  # centre of mass 1.5 cm further in +x after dt = 0.015 s: 1 m/s
    r = hum.reward([0.0], obs, np.ones(17), nxt)
    assert r == pytest.approx(1.25 - 0.1 * 17 * CTRL_SCALE**2 + 5.0, abs=1e-5)
    assert hum.reward([math.pi], obs, np.zeros(17), nxt) == pytest.approx(-1.25 + 5.0, abs=1e-5)


def test_declared_constants_match_the_models() -> None:
    for name in FAMILIES:
        fam = _family(name)
        model = fam.base_model()
        assert model.nu == fam.action_dim and model.opt.timestep == pytest.approx(fam.timestep)
    hum = HumanoidDir().base_model()
    np.testing.assert_allclose(hum.actuator_ctrlrange, [[-CTRL_SCALE, CTRL_SCALE]] * 17)


# ---------------------------------------------------------------------------------------------- gymnasium


@pytest.mark.parametrize("env_id", [i for i, (fam, _) in GYM_ENVS.items() if fam in FAMILIES])
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps == 200
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    bad = [str(w.message) for w in caught if not any(b in str(w.message) for b in _BENIGN)]
    assert not bad, bad
    obs, info = env.reset(seed=0)
    obs2, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs2.shape == env.observation_space.shape and f"reward_{GYM_ENVS[env_id][1]}" in info
    env.close()


# ----------------------------------------------------------------------------------------------- splits


@pytest.mark.parametrize("name", FAMILIES)
def test_splits_are_seeded_and_disjoint(name: str) -> None:
    fam = _family(name)
    a = fam.sample_tasks(np.random.default_rng(7))
    b = fam.sample_tasks(np.random.default_rng(7))
    np.testing.assert_array_equal(a.train, b.train)
    np.testing.assert_array_equal(a.test, b.test)
    assert a.train.shape == (fam.default_n_train, fam.task_dim) and a.test.shape == (fam.default_n_test, fam.task_dim)
    assert a.train.dtype == np.float64
    train_rows = {row.tobytes() for row in a.train}
    test_rows = {row.tobytes() for row in a.test}
    assert len(train_rows) == len(a.train) and len(test_rows) == len(a.test)  # no duplicates
    if name in TWO_TASK:
        np.testing.assert_array_equal(a.train, a.test)
    else:
        assert not train_rows & test_rows
    if name not in TWO_TASK + NO_HINDSIGHT:
        c = fam.sample_tasks(np.random.default_rng(8))
        assert not np.array_equal(a.train, c.train)


def test_paper_task_distributions() -> None:
    rng = np.random.default_rng(0)
    s = HalfCheetahVel().sample_tasks(rng)
    assert s.train.min() >= 0 and s.train.max() <= 3 and (len(s.train), len(s.test)) == (100, 30)
    m = HalfCheetahVel(split="mier").sample_tasks(rng)
    assert m.train.max() <= 1.0 and len(m.train) == 100
    np.testing.assert_allclose(m.test[:, 0], [0.5, 1.0, 1.5, 2.0, 2.5])
    for split in ("medium", "hard"):
        lo, hi = CHEETAH_VEL_SPLITS[split]["train"]
        sp = HalfCheetahVel(split=split).sample_tasks(rng)
        assert sp.train.max() <= hi and sp.test.min() >= 2.5 and sp.test.max() <= 3.0
        assert (len(sp.train), len(sp.test)) == (100, 30)
    with pytest.raises(ValueError, match="unknown split"):
        HalfCheetahVel(split="easy")
    g = AntGoal().sample_tasks(rng)
    assert (len(g.train), len(g.test)) == (150, 30) and np.linalg.norm(g.train, axis=1).max() <= 3.0
    semi = make_family("ant-goal-semicircle").sample_tasks(rng)
    np.testing.assert_allclose(np.linalg.norm(semi.train, axis=1), 2.0)
    assert (semi.train[:, 1] >= 0).all()
    ood = AntDir(split="mier-ood").sample_tasks(rng)
    assert ood.train.max() <= 1.5 * np.pi and ood.test[0, 0] == pytest.approx(1.5 * np.pi) and len(ood.test) == 10
    cheetah_masks = HalfCheetahNegatedJoints().sample_tasks(rng)
    assert ((cheetah_masks.train[:, :5] == -1).sum(1) == 3).all() and (cheetah_masks.train[:, 5] == 1).all()
    assert ((cheetah_masks.test[:, :5] == -1).sum(1) == 2).all() and (cheetah_masks.test[:, 5] == -1).all()
    ant_masks = AntNegatedJoints().sample_tasks(rng)
    assert ant_masks.train.shape == (35, 8) and ant_masks.test.shape == (15, 8)
    assert ((ant_masks.train[:, :7] == -1).sum(1) == 4).all() and (ant_masks.test[:, 7] == -1).all()
    sub = HalfCheetahNegatedJoints().sample_tasks(np.random.default_rng(1), n_train=4, n_test=3)
    assert sub.train.shape == (4, 6) and {r.tobytes() for r in sub.train} <= {r.tobytes() for r in cheetah_masks.train}
    with pytest.raises(ValueError, match="exactly 2"):
        make_family("cheetah-dir").sample_tasks(rng, n_train=5)


# ----------------------------------------------------------------------------------------------- state


@pytest.mark.parametrize("name", FAMILIES)
def test_state_save_restore_is_exact(name: str) -> None:
    fam = _family(name)
    rng = np.random.default_rng(3)
    tasks = fam.sample_tasks(rng).train[:2]
    env = fam.make_env(2)
    env.reset(tasks, rng)
    for _ in range(5):
        env.step(rng.uniform(-1, 1, (2, fam.action_dim)).astype(np.float32))
    state = env.get_state()
    actions = rng.uniform(-1, 1, (6, 2, fam.action_dim)).astype(np.float32)
    first = [env.step(a) for a in actions]
    # restore into the same env and into a fresh one
    for target in (env, fam.make_env(2)):
        obs = target.set_state(state)
        np.testing.assert_array_equal(obs, state.obs)
        np.testing.assert_array_equal(target.current_observation(), state.obs)
        for a, ref in zip(actions, first, strict=True):
            res = target.step(a)
            np.testing.assert_array_equal(res.next_obs, ref.next_obs)
            for kind in fam.reward_kinds:
                np.testing.assert_array_equal(res.rewards[kind], ref.rewards[kind])
            np.testing.assert_array_equal(res.terminated, ref.terminated)
        assert target.t == env.t


# ----------------------------------------------------------------------------------------------- termination


def test_termination_is_stored_apart_from_truncation_and_freezes() -> None:
    fam = HumanoidDir(horizon=120)
    rng = np.random.default_rng(0)
    env = fam.make_env(2)
    env.reset(fam.sample_tasks(rng).train[:2], rng)
    results = [env.step(np.zeros((2, 17), np.float32)) for _ in range(fam.horizon)]
    term = np.stack([r.terminated for r in results])
    trunc = np.stack([r.truncated for r in results])
    assert term[-1].all(), "a passive humanoid falls below z = 1 within 120 steps"
    first = term.argmax(0)
    for i in range(2):
        assert not term[: first[i], i].any() and term[first[i] :, i].all()  # stays terminated
        assert results[first[i]].next_obs[i, 0] < 1.0
        frozen = np.stack([r.next_obs[i] for r in results[first[i] :]])
        assert (frozen == frozen[0]).all()
    assert not trunc[:-1].any() and trunc[-1].all()
    with pytest.raises(RuntimeError, match="horizon"):
        env.step(np.zeros((2, 17), np.float32))


def test_termination_functions_are_pure() -> None:
    z = np.zeros((4, 113))
    z[:, 2] = [0.1, 0.5, 1.5, np.nan]
    tasks = np.zeros((4, 1))
    np.testing.assert_array_equal(AntDir().terminated(tasks, z, None, z), [True, False, True, True])
    np.testing.assert_array_equal(AntDir(terminate_when_unhealthy=False).terminated(tasks, z, None, z), [False] * 4)
    assert not AntGoal().terminated(np.zeros((4, 2)), z, None, z).any()
    assert AntNegatedJoints().terminated(np.ones((4, 8)), z, None, z).tolist() == [True, False, True, True]
    h = np.zeros((3, 378))
    h[:, 0] = [0.9, 1.4, 2.1]
    assert HumanoidDir().terminated(np.zeros((3, 1)), h, None, h).tolist() == [True, False, True]
    c = np.zeros((2, 20))
    assert not HalfCheetahVel().terminated(np.zeros((2, 1)), c, None, c).any()


# ----------------------------------------------------------------------------------------------- negated joints


@pytest.mark.parametrize("name", NO_HINDSIGHT)
def test_negated_joints_really_negate(name: str) -> None:
    fam = _family(name)
    masks = fam.sample_tasks(np.random.default_rng(0))
    mask = masks.test[0]
    ones = np.ones_like(mask)
    rng = np.random.default_rng(5)
    env_mask, env_plain = fam.make_env(1), fam.make_env(1)
    env_mask.reset(mask[None], np.random.default_rng(9))
    env_plain.reset(ones[None], np.random.default_rng(9))
    start = env_plain.get_state()
    for _ in range(10):
        a = rng.uniform(-1, 1, (1, fam.action_dim)).astype(np.float32)
        r_mask = env_mask.step(a)
        r_plain = env_plain.step(mask[None].astype(np.float32) * a)  # the mirrored action, un-negated joints
        np.testing.assert_array_equal(r_mask.next_obs, r_plain.next_obs)
        np.testing.assert_array_equal(env_mask.datas[0].ctrl, mask * a[0])
    # and the mask matters: the same action without it goes elsewhere
    env_plain.set_state(start)
    env_mask.set_state(replace(start, tasks=mask[None].astype(np.float64)))
    a = np.full((1, fam.action_dim), 0.8, np.float32)
    assert not np.array_equal(env_mask.step(a).next_obs, env_plain.step(a).next_obs)


# ----------------------------------------------------------------------------------------------- hygiene


def test_mujoco_warnings_go_to_logging(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import mujoco

    monkeypatch.chdir(tmp_path)
    model = HalfCheetahVel().base_model()  # installs the handler
    data = mujoco.MjData(model)
    data.qvel[:] = 1e12  # beyond mjMAXVAL: MuJoCo warns (bad qvel) and resets the data
    with caplog.at_level(logging.WARNING, logger="metarelabel.mujoco"):
        mujoco.mj_step(model, data)
    assert any("MuJoCo" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and not list(tmp_path.iterdir())


def test_importing_config_does_not_load_mujoco() -> None:
    code = "import sys, metarelabel.config, metarelabel.envs; assert 'mujoco' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------------------------- presets and PEARL


def test_presets() -> None:
    cfg = make_config("cheetah-vel", preset="paper")
    c, e = cfg.collect, cfg.eval
    assert (c.num_initial_steps, c.num_steps_prior, c.num_steps_posterior, c.num_extra_rl_steps_posterior) == (
        2000,
        400,
        0,
        600,
    )
    assert (c.num_train_steps_per_itr, c.embedding_batch_size, c.num_tasks_sample, c.meta_batch) == (2000, 100, 5, 16)
    assert (e.num_evals, e.num_steps_per_eval, e.num_exp_traj_eval) == (1, 600, 2)
    assert (cfg.agent.reward_scale, cfg.agent.kl_lambda) == (5.0, 0.1)
    ant = make_config("ant-goal", preset="paper")
    assert (ant.collect.meta_batch, ant.collect.num_train_steps_per_itr, ant.agent.kl_lambda) == (10, 4000, 1.0)
    assert make_config("cheetah-negated-joints", preset="paper").agent.use_next_obs_in_context
    assert make_config("ant-goal-semicircle", preset="paper").reward.rl == "sparse"
    for name in FAMILIES:
        for preset in ("paper", "fast"):
            validate(make_config(name, preset=preset))


# the CLI tests' tiny budget, with a horizon short enough for MuJoCo
TINY = {**BASE_TINY, "env.params.horizon": "50", "eval.num_steps_per_eval": "100"}


def test_pearl_runs_end_to_end_on_cheetah_vel(tmp_path: Path) -> None:
    cfg = apply_overrides(make_config("cheetah-vel", preset="fast"), TINY)
    res = train(cfg, run_dir=tmp_path / "run", quiet=True)
    assert (tmp_path / "run" / "config.json").exists()
    assert res.final_eval and all(np.isfinite(v) for v in res.final_eval.values() if isinstance(v, float))
