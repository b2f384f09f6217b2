"""``agent.fused`` (agents/fused.py) against the plain autograd step: one update gives the same losses and the same
updated parameters and Adam moments, to float tolerance, from identical agents and generator states."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch

from metarelabel.agents.pearl import PearlAgent
from metarelabel.config import AgentConfig
from metarelabel.config.schema import ConfigError
from metarelabel.data.types import TorchMetaBatch
from tests.test_oracle_losses import _meta

CPU = torch.device("cpu")


CALLS: list[int] = []


@pytest.fixture(autouse=True)
def _count_fused_steps(monkeypatch):
    """Counts the steps that went through the fused path (so a test cannot pass by comparing plain with plain)."""
    import metarelabel.agents.fused as fused_mod

    real = fused_mod.fused_update
    CALLS.clear()

    def counted(*a, **k):
        CALLS.append(1)
        return real(*a, **k)

    monkeypatch.setattr(fused_mod, "fused_update", counted)


def _pair(**kw) -> tuple[PearlAgent, PearlAgent]:
    cfg = AgentConfig(**{"latent_dim": 3, "net_size": 16, "n_layers": 2, "encoder_hidden": (16, 16), **kw})
    plain = PearlAgent(2, 1, cfg, CPU, torch.Generator().manual_seed(0))
    fused = PearlAgent(2, 1, replace(cfg, fused=True), CPU, torch.Generator().manual_seed(0))
    return plain, fused


def _batch(seed: int) -> TorchMetaBatch:
    meta = _meta(4, 16, seed)
    g = torch.Generator().manual_seed(seed + 100)
    rl = meta.rl
    # actions near the tanh edge and a few terminals, so that every branch of the backward passes is exercised
    rl = replace(
        rl,
        action=torch.rand(rl.action.shape, generator=g) * 2 - 1,
        terminated=(torch.rand(rl.reward.shape, generator=g) < 0.2).float(),
    )
    return replace(meta, rl=rl)


def _check(
    plain: PearlAgent, fused: PearlAgent, batch: TorchMetaBatch, steps: int = 1, expect_fused: bool = True
) -> None:
    for step in range(steps):
        info_p = plain.update(batch, torch.Generator().manual_seed(step))
        info_f = fused.update(batch, torch.Generator().manual_seed(step))
        assert list(info_f) == list(info_p)
        for k, v in info_p.items():
            torch.testing.assert_close(info_f[k], v, rtol=1e-5, atol=1e-6, msg=f"step {step}: {k}")
    assert len(CALLS) == (steps if expect_fused else 0)
    for (name, p), q in zip(plain.named_parameters(), fused.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=name)
    for name in ("critic_optim", "actor_optim"):
        sp, sf = getattr(plain, name).state_dict()["state"], getattr(fused, name).state_dict()["state"]
        for i in sp:
            for k in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(sf[i][k], sp[i][k], rtol=1e-4, atol=1e-9, msg=f"{name} {i} {k}")


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"policy_pre_activation_reg": 0.5, "policy_mean_reg": 0.1, "policy_std_reg": 0.2, "kl_lambda": 2.0},
        {"use_next_obs_in_context": True, "n_layers": 1},
    ],
)
def test_one_fused_update_equals_the_plain_one(kw):
    plain, fused = _pair(**kw)
    before = copy.deepcopy(plain.state_dict())
    _check(plain, fused, _batch(0))
    moved = [k for k, v in plain.state_dict().items() if not torch.equal(v, before[k])]
    assert len(moved) == len(before), "every parameter (and the target V) must move in one step"


def test_three_fused_updates_stay_equal_to_the_plain_ones():
    plain, fused = _pair(reward_scale=10.0)
    _check(plain, fused, _batch(1), steps=3)


def test_a_batch_with_weights_takes_the_plain_path():
    plain, fused = _pair()
    batch = _batch(2)
    batch = replace(batch, rl=replace(batch.rl, weight=torch.rand(batch.rl.reward.shape)))
    _check(plain, fused, batch, expect_fused=False)


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"use_information_bottleneck": False}, "fused: needs use_information_bottleneck=true"),
        ({"precision": "bf16"}, "fused: needs precision=fp32"),
        ({"precision": "auto"}, "fused: needs precision=fp32"),
    ],
)
def test_unsupported_settings_are_refused(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        AgentConfig(fused=True, **kw).check()


def test_clamped_factor_variances_pass_no_gradient_in_either_path():
    """Softplus outputs below the variance floor (1e-7) are clamped, and the clamp passes no gradient: one latent
    dimension's factor variances are pushed below it through the encoder's output bias."""
    plain, fused = _pair()
    for a in (plain, fused):
        with torch.no_grad():
            a.encoder.out.bias[a.cfg.latent_dim] = -30.0  # softplus(-30) ~ 1e-13
    _check(plain, fused, _batch(3))


def test_a_tiny_run_with_fused_steps_logs_the_plain_runs_losses(tmp_path):
    """Through the trainer: the first iteration's mean losses of a fused run equal the plain run's."""
    import csv

    from metarelabel.train import train
    from tests.test_config_cli import tiny_config

    rows = {}
    for fused in ("false", "true"):
        cfg = tiny_config(**{"agent.fused": fused, "collect.num_iterations": "1", "agent.n_layers": "2"})
        run = train(cfg, run_dir=tmp_path / fused, quiet=True).run_dir
        with (run / "progress.csv").open() as f:
            rows[fused] = next(csv.DictReader(f))
        assert len(CALLS) == (0 if fused == "false" else cfg.collect.num_train_steps_per_itr)
    for k in ("train/qf_loss", "train/vf_loss", "train/policy_loss", "train/kl_div", "train/z_var"):
        assert float(rows["true"][k]) == pytest.approx(float(rows["false"][k]), rel=1e-4, abs=1e-6), k
