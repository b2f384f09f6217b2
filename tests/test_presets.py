"""Every ``paper`` preset reproduces its reference configuration, reward kinds included.

The expected values below are typed from ``REFERENCE.md`` (Part A §2a defaults, §2b per-env deltas, §3-4 reward
kinds; Part B for DRaT's and MIER's families; HTR §5.1 / A.2 for HTR's), not from the presets' code. A row lists
only what the reference states; task counts are the effective ones (a preset's ``None`` resolves to the family's
default count).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from metarelabel import make_config
from metarelabel.config import RunConfig
from metarelabel.config.presets import PRESETS
from metarelabel.envs.registry import make_family

ROOT = Path(__file__).resolve().parents[1]

# REFERENCE Part A §2a: oyster configs/default.py (plus the constants fixed in code)
DEFAULTS: dict[str, Any] = {
    "collect.num_iterations": 500,
    "collect.num_initial_steps": 2000,
    "collect.num_tasks_sample": 5,
    "collect.num_steps_prior": 400,
    "collect.num_steps_posterior": 0,
    "collect.num_extra_rl_steps_posterior": 400,
    "collect.num_train_steps_per_itr": 2000,
    "collect.meta_batch": 16,
    "collect.batch_size": 256,
    "collect.embedding_batch_size": 64,
    "eval.num_evals": 2,
    "eval.num_steps_per_eval": 600,
    "eval.num_exp_traj_eval": 1,
    "agent.discount": 0.99,
    "agent.reward_scale": 5.0,
    "agent.kl_lambda": 0.1,
    "agent.soft_target_tau": 0.005,
    "agent.latent_dim": 5,
    "agent.net_size": 300,
    "agent.n_layers": 3,
    "agent.encoder_hidden": (200, 200, 200),
    "agent.policy_lr": 3e-4,
    "agent.qf_lr": 3e-4,
    "agent.vf_lr": 3e-4,
    "agent.context_lr": 3e-4,
    "agent.use_next_obs_in_context": False,
    "agent.init": "rlkit",  # §2a: hidden layers rlkit's fanin_init (bound 1/sqrt(out_features))
}

DENSE = {"reward.rl": "dense", "reward.context": "dense", "reward.eval": "dense"}  # sparse_rewards False
OYSTER_SPARSE = {"reward.rl": "dense", "reward.context": "sparse", "reward.eval": "sparse"}  # sparse_rewards 1
SPARSE = {"reward.rl": "sparse", "reward.context": "sparse", "reward.eval": "sparse"}  # HTR, PEARL-sparse, DRaT


def tasks(n_train: int, n_test: int) -> dict[str, int]:
    return {"n_train": n_train, "n_test": n_test}


# §2b sparse-point-robot: n_train 80 / n_eval 20; num_initial_steps 200; num_tasks_sample 10; prior 100,
# posterior 900, extra 0; train_steps 1000; steps_per_eval 400; embedding batch 1024; discount 0.90; reward_scale
# 100; sparse_rewards 1; kl_lambda 1.0; num_exp_traj_eval 5. Still default: meta_batch 16, batch 256, num_evals 2.
SPARSE_POINT_ROBOT = {
    **DEFAULTS,
    **tasks(80, 20),
    "collect.num_initial_steps": 200,
    "collect.num_tasks_sample": 10,
    "collect.num_steps_prior": 100,
    "collect.num_steps_posterior": 900,
    "collect.num_extra_rl_steps_posterior": 0,
    "collect.num_train_steps_per_itr": 1000,
    "eval.num_steps_per_eval": 400,
    "collect.embedding_batch_size": 1024,
    "agent.discount": 0.90,
    "agent.reward_scale": 100.0,
    "agent.kl_lambda": 1.0,
    "eval.num_exp_traj_eval": 5,
    **OYSTER_SPARSE,
}
# §2b cheetah-vel: 100/30 tasks; initial 2000; prior 400, posterior 0, extra 600; num_evals 1; steps_per_eval 600;
# exp_traj 2; embedding 100. Otherwise default.
CHEETAH_VEL = {
    **DEFAULTS,
    **tasks(100, 30),
    "collect.num_initial_steps": 2000,
    "collect.num_steps_prior": 400,
    "collect.num_steps_posterior": 0,
    "collect.num_extra_rl_steps_posterior": 600,
    "eval.num_evals": 1,
    "eval.num_steps_per_eval": 600,
    "eval.num_exp_traj_eval": 2,
    "collect.embedding_batch_size": 100,
    **DENSE,
}
# §2b ant-goal: 150/30 tasks; meta_batch 10; initial 2000; prior 400, extra 600; train_steps 4000; num_evals 1;
# steps_per_eval 600; exp_traj 2; embedding 256; kl_lambda 1.0.
ANT_GOAL = {
    **DEFAULTS,
    **tasks(150, 30),
    "collect.meta_batch": 10,
    "collect.num_initial_steps": 2000,
    "collect.num_steps_prior": 400,
    "collect.num_extra_rl_steps_posterior": 600,
    "collect.num_train_steps_per_itr": 4000,
    "eval.num_evals": 1,
    "eval.num_steps_per_eval": 600,
    "eval.num_exp_traj_eval": 2,
    "collect.embedding_batch_size": 256,
    "agent.kl_lambda": 1.0,
    **DENSE,
}
# §2b humanoid-dir: 100/30 tasks; initial 2000; prior 400, extra 600; train_steps 4000; num_evals 1; steps_per_eval
# 600; exp_traj 2; embedding 256.
HUMANOID_DIR = {
    **DEFAULTS,
    **tasks(100, 30),
    "collect.num_initial_steps": 2000,
    "collect.num_steps_prior": 400,
    "collect.num_extra_rl_steps_posterior": 600,
    "collect.num_train_steps_per_itr": 4000,
    "eval.num_evals": 1,
    "eval.num_steps_per_eval": 600,
    "eval.num_exp_traj_eval": 2,
    "collect.embedding_batch_size": 256,
    **DENSE,
}
# HTR §5.1: 100 train / 100 test tasks in every environment; A.2: meta-batch 16, "all other PEARL hyperparameters
# set to the same as in the PEARL baselines"; sparse reward for meta-training and meta-testing (§4 of Part A).
HTR = {**tasks(100, 100), "collect.meta_batch": 16, **SPARSE}
DYNAMICS_CONTEXT = {"agent.use_next_obs_in_context": True}  # oyster #4: s' in the context when dynamics vary

EXPECTED: dict[str, dict[str, Any]] = {
    # the point robot is oyster's sparse-point-robot, reward kinds included
    "point-robot": SPARSE_POINT_ROBOT,
    "point-robot-far": {**SPARSE_POINT_ROBOT, **HTR},
    "cheetah-vel": CHEETAH_VEL,
    "ant-goal": ANT_GOAL,
    "humanoid-dir": HUMANOID_DIR,
    # (others) cheetah-dir / ant-dir: 2 tasks, meta_batch 4 (the rest of their deltas is not in REFERENCE)
    "cheetah-dir": {**tasks(2, 2), "collect.meta_batch": 4, **DENSE},
    "ant-dir": {**tasks(2, 2), "collect.meta_batch": 4, **DENSE},
    # (others) walker/hopper-rand-params: 40/10 tasks, use_next_obs_in_context True, otherwise default
    "hopper-params": {**DEFAULTS, **tasks(40, 10), **DYNAMICS_CONTEXT, **DENSE},
    "walker2d-params": {**DEFAULTS, **tasks(40, 10), **DYNAMICS_CONTEXT, **DENSE},
    # HTR's locomotion families: ant-goal's deltas (the closest PEARL baseline) with HTR's changes
    "ant-goal-semicircle": {**ANT_GOAL, **HTR},
    "wheeled-goal": {**ANT_GOAL, **HTR},
    # MIER's PEARL baselines on negated joints (Part B §1.6 task counts), deltas of the closest oyster env
    "cheetah-negated-joints": {**CHEETAH_VEL, **tasks(10, 10), **DYNAMICS_CONTEXT},
    "ant-negated-joints": {**HUMANOID_DIR, **tasks(35, 15), **DYNAMICS_CONTEXT},
    # DRaT (Part B §2.4-2.5): "the hyper-parameters about meta-RL the same as those in PEARL's source code", i.e. the
    # oyster config of the same robot and task where one exists, else the defaults; sparse reward everywhere,
    # s' in the context. Task counts: the families' (not in REFERENCE).
    "ant-goal-params-sparse": {**{k: v for k, v in ANT_GOAL.items() if not k.startswith("n_")}, **SPARSE},
    "humanoid-goal-params-sparse": {**{k: v for k, v in HUMANOID_DIR.items() if not k.startswith("n_")}, **SPARSE},
    "reacher3d-goal-params": {**DEFAULTS, **SPARSE},
    # DRaT's point robot with mass and damping: sparse-point-robot's hyperparameters (horizon 20), sparse reward
    # everywhere ([decision] of docs/envs.md: goals vary as in DRaT's family 1; Part B §2.4 lists it with the
    # dense family).
    "point-robot-params": {**SPARSE_POINT_ROBOT, **SPARSE},
}
for name in ("ant-goal-params-sparse", "humanoid-goal-params-sparse", "reacher3d-goal-params"):
    EXPECTED[name].update(DYNAMICS_CONTEXT)
EXPECTED["point-robot-params"].update(DYNAMICS_CONTEXT)


def actual(cfg: RunConfig, key: str) -> Any:
    """The config's value of ``key`` (``n_train`` / ``n_test``: the effective task counts)."""
    if key in ("n_train", "n_test"):
        set_ = cfg.env.n_train_tasks if key == "n_train" else cfg.env.n_test_tasks
        if set_ is not None:
            return set_
        fam = make_family(cfg.env.family, **cfg.env.params)
        return fam.default_n_train if key == "n_train" else fam.default_n_test
    value: Any = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


def mismatches(cfg: RunConfig, expected: dict[str, Any]) -> list[str]:
    """``"<key>: preset <value>, reference <value>"`` for every key where the config differs from the row."""
    out = []
    for key, want in expected.items():
        got = actual(cfg, key)
        if got != want:
            out.append(f"{key}: preset {got!r}, reference {want!r}")
    return out


def test_every_family_with_a_paper_preset_has_a_reference_row():
    assert set(EXPECTED) == {f for f, presets in PRESETS.items() if "paper" in presets}


@pytest.mark.parametrize("family", sorted(EXPECTED))
def test_paper_preset_matches_the_reference(family):
    cfg = make_config(family, preset="paper")
    assert mismatches(cfg, EXPECTED[family]) == []


@pytest.mark.parametrize(
    "mutate",
    [
        lambda c: replace(c, collect=replace(c.collect, meta_batch=17)),
        lambda c: replace(c, collect=replace(c.collect, num_steps_posterior=800)),
        lambda c: replace(c, reward=replace(c.reward, context="dense")),
        lambda c: replace(c, env=replace(c.env, n_test_tasks=100)),
        lambda c: replace(c, agent=replace(c.agent, init="fan_in")),
        lambda c: replace(c, eval=replace(c.eval, num_exp_traj_eval=1)),
    ],
)
def test_a_changed_preset_value_is_caught(monkeypatch, mutate):
    """The table has teeth: a preset with one value changed no longer matches its row."""
    paper = PRESETS["point-robot"]["paper"]
    monkeypatch.setitem(PRESETS["point-robot"], "paper", lambda cfg: mutate(paper(cfg)))
    assert mismatches(make_config("point-robot", preset="paper"), EXPECTED["point-robot"]) != []


def test_point_robot_fast_is_the_dense_variant():
    """``point-robot`` ``fast`` is PEARL with dense reward (README): every reward kind dense, on purpose."""
    cfg = make_config("point-robot", preset="fast")
    assert (cfg.reward.rl, cfg.reward.context, cfg.reward.eval) == ("dense", "dense", "dense")


def test_fast_presets_keep_the_fan_in_init_and_paper_presets_rlkit():
    """rlkit's init does not learn the dense point robot on the fast budget (presets_point_robot.FAST_INIT)."""
    for family in PRESETS:
        assert make_config(family, preset="paper").agent.init == "rlkit", family
        assert make_config(family, preset="fast").agent.init == "fan_in", family


def test_point_robot_far_fast_is_htrs_setting():
    """The main job's preset: sparse reward only and HTR's 100 / 100 tasks."""
    cfg = make_config("point-robot-far", preset="fast")
    assert (cfg.reward.rl, cfg.reward.context, cfg.reward.eval) == ("sparse", "sparse", "sparse")
    assert (cfg.env.n_train_tasks, cfg.env.n_test_tasks) == (100, 100)


def test_oracle_sweep_is_htrs_oracle():
    """HTR's oracle: the critic trains on dense reward, adaptation (context) and evaluation use sparse reward only.
    The dense-context variant has its own, explicit name and root."""
    from metarelabel.experiments.sweep import expand, load_spec

    sweeps = ROOT / "examples" / "sweeps"
    kinds = {}
    for name in ("htr_point_robot_oracle", "htr_point_robot_oracle_dense_context"):
        points = expand(load_spec(sweeps / f"{name}.toml"))
        kinds[name] = {(p.config.reward.rl, p.config.reward.context, p.config.reward.eval) for p in points}
    assert kinds["htr_point_robot_oracle"] == {("dense", "sparse", "sparse")}
    assert kinds["htr_point_robot_oracle_dense_context"] == {("dense", "dense", "sparse")}


@pytest.mark.parametrize(("part", "family"), [("wheeled", "wheeled-goal"), ("ant", "ant-goal-semicircle")])
def test_htr_mujoco_sweeps_are_the_papers_three_methods(part, family):
    """scripts/reproduce_htr_mujoco.sh's specs: PEARL-sparse (sparse reward everywhere), HTR's oracle (dense critic,
    sparse context and evaluation) and HTR-SER / HTR-EC at K = 0.3 on the sparse reward, seeds 0 and 1, 5 train
    tasks evaluated, each in its own directory under runs/htr-mujoco/<family>/ (the script's root rewrite needs it)."""
    from metarelabel.experiments.sweep import expand, load_spec

    sweeps = ROOT / "examples" / "sweeps"
    want = {
        f"htr_{part}_pearl_sparse": ("main", {("pearl", "sparse", "sparse", "sparse")}),
        f"htr_{part}_oracle": ("oracle", {("pearl", "dense", "sparse", "sparse")}),
        f"htr_{part}": ("k03", {(a, "sparse", "sparse", "sparse") for a in ("htr-ser", "htr-ec")}),
    }
    for name, (leaf, methods) in want.items():
        spec = load_spec(sweeps / f"{name}.toml")
        assert spec.root == Path("runs/htr-mujoco") / family / leaf, name
        points = expand(spec)
        assert {(p.algo, p.config.reward.rl, p.config.reward.context, p.config.reward.eval) for p in points} == methods
        assert sorted(p.seed for p in points) == sorted([0, 1] * len(methods))
        assert {(p.config.env.family, p.config.eval.n_train_tasks) for p in points} == {(family, 5)}
        assert all(p.config.relabel.k == 0.3 for p in points if p.algo.startswith("htr"))


def test_every_example_sweep_expands_and_validates():
    """Each committed sweep spec (the reproduction scripts run them) builds and validates every point."""
    from metarelabel.experiments.sweep import expand, load_spec

    specs = sorted((ROOT / "examples" / "sweeps").glob("*.toml"))
    assert len(specs) >= 10
    for path in specs:
        points = expand(load_spec(path))
        assert points, path.name
    reacher = {p.config.algo for p in expand(load_spec(ROOT / "examples" / "sweeps" / "drat_reacher3d.toml"))}
    assert {"hfr", "mql", "drat", "pearl", "air"} <= reacher
