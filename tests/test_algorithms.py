"""Contracts that hold for every registered algorithm (parametrised over the registry, so a new one is covered
without edits): capabilities checked up front, validation once per run, strategies leave the agent and the buffers
alone, collection stores what importance weighting needs, optional batch fields survive slot replacement."""

from __future__ import annotations

import importlib
from dataclasses import replace

import numpy as np
import pytest
import torch

import metarelabel.config.validate as validate_mod
from metarelabel import apply_overrides, make_config
from metarelabel.algorithms import ALGORITHMS, Algorithm, get_algorithm, register_algorithm
from metarelabel.cli import main
from metarelabel.config import ConfigError
from metarelabel.data.types import Transitions
from metarelabel.envs.base import CAPABILITIES
from metarelabel.envs.registry import family_names, make_family
from metarelabel.relabel.base import replace_slots
from metarelabel.train import Trainer
from tests.test_config_cli import TINY, tiny_overrides

NAMES = list(ALGORITHMS)
train_mod = importlib.import_module("metarelabel.train")  # the package re-exports the function `train`


def tiny_trainer(algo: str, family: str = "point-robot-far") -> Trainer:
    cfg = apply_overrides(make_config(family, algo=algo), {**tiny_overrides(algo), "device": "cpu"})
    return Trainer.create(cfg)


def test_registry_is_the_one_list_and_names_resolve():
    for a in ALGORITHMS.values():
        assert get_algorithm(a.name) is a
        assert all(get_algorithm(alias) is a for alias in a.aliases)
        assert a.requires <= set(CAPABILITIES), f"{a.name} requires an undefined capability"
    with pytest.raises(ConfigError, match="did you mean 'htr-ser'"):
        get_algorithm("htr-sr")
    with pytest.raises(ValueError, match="already registered"):
        register_algorithm(Algorithm("pearl", ALGORITHMS["pearl"].agent, ALGORITHMS["pearl"].strategy, "dup"))


@pytest.mark.parametrize("algo", NAMES)
def test_family_capabilities_are_checked_before_any_work(algo, capsys, monkeypatch):
    """Every family that lacks something the algorithm needs is refused with exit 2 and one line naming it;
    nothing is trained (train() would be the first to do work)."""
    a = get_algorithm(algo)
    lacking = [f for f in family_names() if a.requires - make_family(f).capabilities]
    assert a.requires or not lacking
    if "hindsight_task" in a.requires:
        assert "point-robot-params" in lacking  # its dynamics vary: a reached state names no task
    if "hindsight_goal" in a.requires:  # but it names a goal, under the dynamics the episode had
        assert "hopper-params" in lacking and "point-robot-params" not in lacking
    started = []
    monkeypatch.setattr(train_mod, "Trainer", lambda *a, **k: started.append(1))
    for family in lacking:
        code = main(["train", "--family", family, "--algo", algo, "--preset", "fast"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1, err
        missing = sorted(a.requires - make_family(family).capabilities)
        assert err.startswith("metarelabel: error: algo") and all(m in err for m in missing), err
    assert not started


def test_validation_runs_once_per_run(tmp_path, monkeypatch):
    calls = []
    real = validate_mod.validate

    def counting(cfg):
        calls.append(cfg)
        return real(cfg)

    monkeypatch.setattr(train_mod, "validate", counting)
    overrides = [f"{k}={v}" for k, v in TINY.items()]
    assert main(["train", "--family", "point-robot", *overrides, "--run-dir", str(tmp_path / "r"), "--quiet"]) == 0
    assert len(calls) == 1


@pytest.mark.parametrize("algo", NAMES)
def test_strategy_reads_but_never_writes_agent_or_buffers(algo):
    tr = tiny_trainer(algo)
    tr.collect_iteration()
    params = [p.detach().clone() for p in tr.agent.parameters()]
    sizes = (tr.rl_buffer.sizes.copy(), tr.enc_buffer.sizes.copy())
    rl_obs = tr.rl_buffer.state_dict()["obs"].copy()
    ids = np.array([0, 1, 2, 3])
    batch, info = tr.relabeler.sample(ids, np.random.default_rng(0), iteration=0)
    fit = tr.relabeler.fit(batch, iteration=0)
    for p, q in zip(tr.agent.parameters(), params, strict=True):
        assert torch.equal(p, q) and p.grad is None
    assert np.array_equal(tr.rl_buffer.sizes, sizes[0]) and np.array_equal(tr.enc_buffer.sizes, sizes[1])
    assert np.array_equal(tr.rl_buffer.state_dict()["obs"], rl_obs)
    # the meta-batch: one slot per requested task, the configured sizes, all keys namespaced
    c = tr.cfg.collect
    assert batch.rl.obs.shape[:2] == (4, c.batch_size) and batch.context.obs.shape[:2] == (4, c.embedding_batch_size)
    assert batch.tasks.shape == (4, tr.family.task_dim) and batch.relabeled.shape == (4,)
    assert all(k.startswith("relabel/") for k in {**info, **fit})
    # the strategy's state survives a checkpoint round trip into a fresh strategy
    fresh = tiny_trainer(algo).relabeler
    fresh.load_state_dict(tr.relabeler.state_dict())
    assert type(fresh.state_dict()) is dict


def test_htr_ser_trains_on_a_goal_and_dynamics_family_under_each_slots_own_dynamics():
    """point-robot-params (goal and mass/damping): collected episodes are relabelled to the position they reached
    and keep the dynamics exponents of the task that collected them; a train step on that batch is finite."""
    tr = tiny_trainer("htr-ser", "point-robot-params")
    tr.relabeler.cfg = replace(tr.relabeler.cfg, k=1.0)
    tr.collect_iteration()
    ids = np.arange(4)
    batch, _ = tr.relabeler.sample(ids, np.random.default_rng(0), iteration=0)
    assert batch.relabeled.all()
    np.testing.assert_array_equal(batch.tasks[:, 2:], tr.split.train[ids, 2:])
    assert not np.allclose(batch.tasks[:, :2], tr.split.train[ids, :2])
    # every reward is the family's under the hindsight task (goal reached, own dynamics)
    for part, kind in ((batch.rl, tr.cfg.reward.rl), (batch.context, tr.cfg.reward.context)):
        want = tr.family.reward(batch.tasks[:, None], part.obs, part.action, part.next_obs, kind)
        np.testing.assert_allclose(part.reward, want, atol=1e-6)
    losses = tr.train_steps(2)
    assert losses and all(np.isfinite(v) for v in losses.values())


@pytest.mark.parametrize("algo", NAMES)
def test_collection_stores_the_behaviour_distribution(algo):
    """The stored pre-tanh action reproduces the stored action and, through Agent.log_prob under the latent it
    was collected with, the stored behaviour log-probability."""
    from metarelabel.collect import rollout

    tr = tiny_trainer(algo)
    ids = np.arange(3)
    z = torch.randn(3, tr.agent.latent_dim, generator=torch.Generator().manual_seed(0))
    eps = rollout(tr.envs.get(3), tr.agent, tr.split.train[ids], z, tr.family.horizon, tr.act_rng)
    np.testing.assert_allclose(np.tanh(eps.pre_tanh), eps.action, atol=1e-6)
    obs = torch.from_numpy(eps.obs).reshape(-1, tr.family.obs_dim)
    zz = z[:, None, :].expand(3, tr.family.horizon, -1).reshape(-1, z.shape[-1])
    with torch.no_grad():
        lp = tr.agent.log_prob(obs, zz, torch.from_numpy(eps.pre_tanh).reshape(-1, tr.family.action_dim))
    np.testing.assert_allclose(lp.numpy(), eps.log_prob.reshape(-1), rtol=1e-5, atol=1e-5)
    tr.rl_buffer.add(ids, eps)
    got = tr.rl_buffer.sample(ids, 8, np.random.default_rng(0), "sparse")
    np.testing.assert_allclose(np.tanh(got.pre_tanh), got.action, atol=1e-6)


def test_replace_slots_keeps_every_field_and_fills_optional_ones():
    def batch(value: float, t: int, weight: bool) -> Transitions:
        full = np.full((t, 3), value, np.float32)
        return Transitions(
            obs=np.full((t, 3, 2), value, np.float32),
            action=np.full((t, 3, 1), value, np.float32),
            reward=full,
            next_obs=np.full((t, 3, 2), value, np.float32),
            terminated=full,
            truncated=full,
            log_prob=full,
            pre_tanh=np.full((t, 3, 1), value, np.float32),
            weight=np.full((t, 3), 7.0, np.float32) if weight else None,
        )

    out = replace_slots(batch(0.0, 3, weight=False), np.array([False, True, False]), batch(1.0, 1, weight=True))
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh"):
        v = getattr(out, name)
        assert (v[1] == 1.0).all() and (v[[0, 2]] == 0.0).all(), name
    np.testing.assert_array_equal(out.weight, [[1, 1, 1], [7, 7, 7], [1, 1, 1]])  # "not given" is weight 1
    assert out.bootstrap is None
