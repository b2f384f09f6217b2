"""Randomised-dynamics families: every parameter of every family built on ``RandParamsMixin`` takes effect and
derived constants follow, the point robot's mass and damping, hand-computed rewards, the walker's MIER OOD split
(oracle and law of its test tasks), presets, and a tiny PEARL run on hopper-params.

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
from metarelabel.envs.rand_params import HopperParams, PointRobotParams, Walker2dParams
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


# the walker's 28 exponents (Gymnasium walker2d.xml): 7 masses, 7 y-moments (base 1.5), 6 dampings (1.3), 8 frictions
WALKER_BASES = np.array([1.5] * 14 + [1.3] * 6 + [1.5] * 8)


def multiplier_moments(base: float, limit: float = 3.0) -> tuple[float, float]:
    """Mean and standard deviation of ``base ** U(-limit, limit)`` in closed form."""
    k = 2 * limit * np.log(base)
    mean = (base**limit - base**-limit) / k
    second = (base ** (2 * limit) - base ** (-2 * limit)) / (2 * k)
    return mean, float(np.sqrt(second - mean**2))


def test_walker_mier_ood_split_follows_the_reference_rule() -> None:
    """MIER ``walker_rand_params_wrapper.py`` (``task_mode="ood"``): 40 train tasks ``U(-3, 3)`` drawn first, then
    20 test tasks whose multipliers are ``|N(mean + 5 std, std)|`` of the train multipliers, element by element;
    replayed here on the same generator with the normal written as ``loc + scale * z``."""
    fam = Walker2dParams(split="mier-ood")
    assert (fam.default_n_train, fam.default_n_test) == (40, 20)
    assert (Walker2dParams().default_n_train, Walker2dParams().default_n_test) == (40, 10)  # the benchmark's
    np.testing.assert_array_equal(fam.param_bases(), WALKER_BASES)
    split = fam.sample_tasks(np.random.default_rng(11))
    assert split.train.shape == (40, 28) and split.test.shape == (20, 28)
    rng = np.random.default_rng(11)
    train = rng.uniform(-3.0, 3.0, size=(40, 28))
    m = WALKER_BASES**train
    mean = m.sum(axis=0) / 40
    std = np.sqrt(((m - mean) ** 2).sum(axis=0) / 40)  # population std, as np.std in the reference
    z = rng.standard_normal((20, 28))
    test = np.log(np.abs(mean + 5 * std + std * z)) / np.log(WALKER_BASES)
    np.testing.assert_array_equal(split.train, train)
    np.testing.assert_allclose(split.test, test, rtol=1e-12, atol=1e-12)
    # the train tasks stay in the benchmark's range; the test tasks lie beyond it
    assert np.abs(split.train).max() <= 3.0
    assert (split.test.mean(axis=1) > 3.0).all() and (split.test > 3.0).mean() > 0.95
    # a model built for a test task carries those multipliers (x 5.5 on average for the masses)
    mult = fam.multipliers(split.test[0])
    mass = fam.param_layout()[0]
    np.testing.assert_allclose(mult["body_mass"].flat[mass.index], 1.5 ** split.test[0, :7], rtol=1e-12)


def test_walker_mier_ood_test_law() -> None:
    """With many tasks the test multipliers follow ``N(mu + 5 sd, sd)``, ``mu, sd`` the closed-form moments of
    ``base ** U(-3, 3)`` (base 1.5: 1.266, 0.849; base 1.3: 1.107, 0.493), and the train ones ``U(-3, 3)``."""
    split = Walker2dParams(split="mier-ood").sample_tasks(np.random.default_rng(3), n_train=20_000, n_test=20_000)
    m = WALKER_BASES**split.test
    for base, cols in ((1.5, WALKER_BASES == 1.5), (1.3, WALKER_BASES == 1.3)):
        mu, sd = multiplier_moments(base)
        # atol: the train tasks' estimate of 5 sd moves the centre by up to about 0.07 at 20,000 tasks
        np.testing.assert_allclose(m[:, cols].mean(axis=0), mu + 5 * sd, atol=0.15)
        np.testing.assert_allclose(m[:, cols].std(axis=0), sd, atol=0.05)
    assert multiplier_moments(1.5) == pytest.approx((1.2655, 0.8494), abs=1e-3)
    np.testing.assert_allclose(split.train.mean(axis=0), 0.0, atol=0.15)
    np.testing.assert_allclose(split.train.var(axis=0), 3.0, atol=0.2)  # var of U(-3, 3)


def test_walker_mier_ood_split_is_seeded_and_checked() -> None:
    fam = make_family("walker2d-params", split="mier-ood")
    a, b = fam.sample_tasks(np.random.default_rng(5)), fam.sample_tasks(np.random.default_rng(5))
    np.testing.assert_array_equal(a.train, b.train)
    np.testing.assert_array_equal(a.test, b.test)
    c = fam.sample_tasks(np.random.default_rng(6))
    assert not np.array_equal(a.train, c.train) and not np.array_equal(a.test, c.test)
    small = fam.sample_tasks(np.random.default_rng(5), n_train=3, n_test=4)
    assert small.train.shape == (3, 28) and small.test.shape == (4, 28)
    with pytest.raises(ValueError, match="n_train >= 2"):
        fam.sample_tasks(np.random.default_rng(5), n_train=1)
    with pytest.raises(ValueError, match="unknown split 'mier-ood' for hopper-params"):
        make_family("hopper-params", split="mier-ood")
    with pytest.raises(ValueError, match="shape"):
        fam.sample_shifted_params(np.random.default_rng(0), np.zeros((1, 28)), 2)


def test_walker_mier_ood_test_tasks_simulate() -> None:
    """The heavier, stiffer test dynamics step without blowing up."""
    fam = Walker2dParams(split="mier-ood")
    test = fam.sample_tasks(np.random.default_rng(0)).test
    env = fam.make_env(4)
    env.reset(test[:4], np.random.default_rng(1))
    rng = np.random.default_rng(2)
    for _ in range(30):
        res = env.step(rng.uniform(-1, 1, size=(4, 6)).astype(np.float32))
        assert np.isfinite(res.next_obs).all() and np.isfinite(res.rewards["dense"]).all()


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


def test_mier_paper_preset_on_the_walker_ood_split() -> None:
    """MIER ``configs/envs/ood/walker-rand-params.json``: the benchmark's schedule (1000 epochs, 400 / 600 steps,
    400 adaptation steps, 5 repeats) with 40 / 20 tasks and 256-256 actor and critics. The split and the widths are
    overrides (a preset is built before ``env.params``), as for ant-dir's OOD split (``docs/mier.md``)."""
    cfg = apply_overrides(
        make_config("walker2d-params", preset="paper", algo="mier"),
        {"env.params.split": "mier-ood", "agent.net_size": "256", "agent.n_layers": "2"},
    )
    validate(cfg)
    fam = make_family(cfg.env.family, **cfg.env.params)
    split = fam.sample_tasks(np.random.default_rng(0), cfg.env.n_train_tasks, cfg.env.n_test_tasks)
    assert (len(split.train), len(split.test)) == (40, 20)
    c = cfg.collect
    assert c.num_iterations == 1000 and c.num_initial_steps == 5 * 400 and c.num_train_steps_per_itr == 1000
    assert (c.num_steps_prior, c.num_extra_rl_steps_posterior, c.batch_size) == (400, 600, 400)
    assert (cfg.agent.net_size, cfg.agent.n_layers) == (256, 2)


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
