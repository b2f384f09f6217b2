"""MuJoCo locomotion families: hand-computed rewards, hindsight scores, task distributions, termination, negated
joints, warning routing, presets, and one PEARL run end to end on HalfCheetah-Vel.

The contract every family shares (step rewards equal to the pure reward, capabilities, splits, save/restore,
Gymnasium checks) is tested once for all registered families in ``tests/test_family_contract.py``."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config, train, validate
from metarelabel.envs import make_family
from metarelabel.envs.ant import AntDir, AntGoal, AntNegatedJoints
from metarelabel.envs.cheetah import CHEETAH_VEL_SPLITS, HalfCheetahNegatedJoints, HalfCheetahVel
from metarelabel.envs.humanoid import CTRL_SCALE, HumanoidDir
from metarelabel.envs.mujoco_base import MujocoBatchedEnv, MujocoFamily
from metarelabel.envs.registry import family_names
from tests.test_config_cli import TINY as BASE_TINY

torch.set_num_threads(1)

NEGATED_JOINTS = ("cheetah-negated-joints", "ant-negated-joints")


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


def test_humanoid_ctrl_range() -> None:
    hum = HumanoidDir().base_model()
    np.testing.assert_allclose(hum.actuator_ctrlrange, [[-CTRL_SCALE, CTRL_SCALE]] * 17)


# ----------------------------------------------------------------------------------------------- splits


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


@pytest.mark.parametrize("name", NEGATED_JOINTS)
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
    for name in family_names():
        if isinstance(make_family(name), MujocoFamily):
            for preset in ("paper", "fast"):
                validate(make_config(name, preset=preset))


# the CLI tests' tiny budget, with a horizon short enough for MuJoCo
TINY = {**BASE_TINY, "env.params.horizon": "50", "eval.num_steps_per_eval": "100"}


def test_pearl_runs_end_to_end_on_cheetah_vel(tmp_path: Path) -> None:
    cfg = apply_overrides(make_config("cheetah-vel", preset="fast"), TINY)
    res = train(cfg, run_dir=tmp_path / "run", quiet=True)
    assert (tmp_path / "run" / "config.json").exists()
    assert res.final_eval and all(np.isfinite(v) for v in res.final_eval.values() if isinstance(v, float))
