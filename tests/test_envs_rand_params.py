"""Randomised-dynamics families: every parameter of every family built on ``RandParamsMixin`` takes effect and
derived constants follow, the point robot's mass and damping, hand-computed rewards, presets, and a tiny PEARL run on
hopper-params.

The contract every family shares (step rewards equal to the pure reward, capabilities, splits, save/restore,
Gymnasium checks) is tested once for all registered families in ``tests/test_family_contract.py``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config, train, validate
from metarelabel.envs import make_family
from metarelabel.envs.ant import AntGoalParamsSparse
from metarelabel.envs.mixins import RAND_PARAM_BASES, RandParamsMixin
from metarelabel.envs.rand_params import HopperParams, PointRobotParams
from metarelabel.envs.registry import family_names
from tests.mujoco_helpers import contact_states, step_state
from tests.test_config_cli import TINY as BASE_TINY

torch.set_num_threads(1)

RAND_PARAMS = [n for n in family_names() if isinstance(make_family(n), RandParamsMixin)]
"""Every registered family whose dynamics are rand_param_envs multipliers (MuJoCo)."""
FAMILIES = ("hopper-params", "walker2d-params", "ant-goal-params-sparse", "point-robot-params")


# ----------------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("name", RAND_PARAMS)
def test_every_randomised_parameter_takes_effect(name: str) -> None:
    import mujoco

    fam = make_family(name)
    assert isinstance(fam, RandParamsMixin)
    base = fam.base_model()
    layout = fam.param_layout()
    assert [b.field for b in layout] == [f for f in RAND_PARAM_BASES if f in fam.rand_fields]
    assert layout[-1].stop == fam.n_params == fam.task_dim - fam.param_offset
    contacts = contact_states(fam, fall_flat=True) if "geom_friction" in fam.rand_fields else {}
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
    m = fam.multipliers(task)
    mass = layout[0].index
    np.testing.assert_allclose(m["body_mass"].flat[mass], 2.25)
    assert (np.delete(m["body_mass"].reshape(-1), mass) == 1.0).all() and m["body_mass"][0] == 1.0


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


# ----------------------------------------------------------------------------------------------- splits


def test_split_sizes_and_point_robot_exponents() -> None:
    assert make_family("hopper-params").default_n_train == 40 and make_family("walker2d-params").default_n_test == 10
    fam = PointRobotParams()
    split = fam.sample_tasks(np.random.default_rng(7))
    assert (len(split.train), len(split.test)) == (80, 20)
    u = np.concatenate([split.train, split.test])[:, 2:]
    assert np.abs(u).max() <= fam.log_scale_limit and np.abs(u).max() > 0.8 * fam.log_scale_limit
    goals = split.train[:, :2]
    np.testing.assert_allclose(np.linalg.norm(goals, axis=1), 1.0)
    fixed = PointRobotParams(fixed_goal=(0.5, 0.5)).sample_tasks(np.random.default_rng(7))
    assert (fixed.train[:, :2] == 0.5).all() and (fixed.test[:, :2] == 0.5).all()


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
