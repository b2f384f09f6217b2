"""``agent.fused`` (agents/fused.py) against the plain autograd step: one update gives the same losses and the same
updated parameters and Adam moments, to float tolerance, from identical agents and generator states."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch

from metarelabel.agents.networks import LOG_STD_MAX, LOG_STD_MIN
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


def _pair(act_dim: int = 1, **kw) -> tuple[PearlAgent, PearlAgent]:
    cfg = AgentConfig(**{"latent_dim": 3, "net_size": 16, "n_layers": 2, "encoder_hidden": (16, 16), **kw})
    plain = PearlAgent(2, act_dim, cfg, CPU, torch.Generator().manual_seed(0))
    fused = PearlAgent(2, act_dim, replace(cfg, fused=True), CPU, torch.Generator().manual_seed(0))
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
    plain: PearlAgent,
    fused: PearlAgent,
    batch: TorchMetaBatch,
    steps: int = 1,
    expect_fused: bool = True,
    moment_atol: float = 0.0,
) -> None:
    """``moment_atol``: an absolute tolerance of the Adam moments relative to each moment tensor's largest entry
    (order-one gradients leave rounding differences of ~1e-6 of that in entries that nearly cancel)."""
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
                atol = max(1e-9, moment_atol * sp[i][k].abs().max().item())
                torch.testing.assert_close(sf[i][k], sp[i][k], rtol=1e-4, atol=atol, msg=f"{name} {i} {k}")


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


def _batch2(seed: int, act_dim: int = 2) -> TorchMetaBatch:
    """``_meta`` with 3 tasks, 12 RL and 7 context rows and ``act_dim`` action dimensions."""
    return _meta(3, 12, seed, act_dim=act_dim, nc=7)


def _perturb(plain: PearlAgent, fused: PearlAgent, seed: int = 7, scale: float = 0.5) -> None:
    """Adds the same N(0, scale^2) noise to every parameter of both agents: the output layers leave their
    U(-1e-3, 1e-3) initialisation, so that the policy mean, its log-std and the posterior mean are of order one and
    every term of the losses that is quadratic in them counts (at init they are ~1e-6)."""
    g = torch.Generator().manual_seed(seed)
    noise = [torch.randn(p.shape, generator=g) * scale for p in plain.parameters()]
    with torch.no_grad():
        for a in (plain, fused):
            for p, e in zip(a.parameters(), noise, strict=True):
                p.add_(e)


def test_fused_updates_equal_the_plain_ones_with_order_one_outputs_and_two_action_dims():
    """Every regulariser, a non-default KL weight and reward scale, two action dimensions (the regularisers' means
    run over N * act_dim entries) and outputs of order one: three steps, every diagnostic, parameter and moment."""
    kw = {
        "policy_pre_activation_reg": 0.3,
        "policy_mean_reg": 0.2,
        "policy_std_reg": 0.4,
        "kl_lambda": 0.5,
        "reward_scale": 3.0,
        "discount": 0.9,
    }
    plain, fused = _pair(act_dim=2, **kw)
    _perturb(plain, fused)
    with torch.no_grad():  # a posterior mean far from 0 (the KL's mean term)
        for a in (plain, fused):
            a.encoder.out.bias[: a.cfg.latent_dim] += torch.tensor([1.5, -1.0, 0.7])
    _check(plain, fused, _batch2(4), steps=3, moment_atol=1e-5)


def _raw_log_std(agent: PearlAgent, batch: TorchMetaBatch) -> torch.Tensor:
    """The policy's unclamped log-std on the batch's observations with z = 0 (a rough picture of the step's)."""
    x = torch.cat([batch.rl.obs.reshape(-1, 2), torch.zeros(batch.rl.reward.numel(), agent.cfg.latent_dim)], -1)
    return agent.policy.log_std_head(agent.policy.net.trunk(x)).detach()


def _spread_log_std(plain: PearlAgent, fused: PearlAgent, scale: float, bias: float) -> None:
    w = torch.randn(2, 16, generator=torch.Generator().manual_seed(9)) * scale
    with torch.no_grad():
        for a in (plain, fused):
            a.policy.log_std_head.weight.copy_(w)
            a.policy.log_std_head.bias.fill_(bias)


def test_fused_update_with_log_stds_above_the_upper_clamp_bound():
    """The policy's raw log-std lies above LOG_STD_MAX on some rows and inside the bounds on others: the clamped
    rows take the bound's value forward and pass no gradient to the log-std head, as autograd's clamp; two steps."""
    plain, fused = _pair(act_dim=2, policy_std_reg=0.3, use_next_obs_in_context=True)
    _perturb(plain, fused, seed=8, scale=0.3)
    _spread_log_std(plain, fused, 3.0, 1.0)
    batch = _batch2(5)
    raw = _raw_log_std(plain, batch)
    assert (raw > LOG_STD_MAX + 1).any() and (raw < LOG_STD_MAX - 1).any() and (raw > LOG_STD_MIN + 5).all()
    _check(plain, fused, batch, steps=2, moment_atol=1e-5)


def test_fused_update_with_log_stds_below_the_lower_clamp_bound():
    """Raw log-stds far below LOG_STD_MIN on some rows: the forward pass (log-density, losses) uses the bound.
    Only the step's diagnostics are compared: at std = exp(-20) the log-density's gradient is the difference of
    two terms of order 1 / (N std) ~ 1e7, whose float32 rounding differs between any two implementations."""
    plain, fused = _pair(act_dim=2, policy_std_reg=0.3)
    _perturb(plain, fused, seed=8, scale=0.3)
    _spread_log_std(plain, fused, 25.0, -9.0)
    batch = _batch2(5)
    raw = _raw_log_std(plain, batch)
    assert (raw < LOG_STD_MIN - 5).any() and ((raw > LOG_STD_MIN + 1) & (raw < LOG_STD_MAX - 1)).any()
    info_p = plain.update(batch, torch.Generator().manual_seed(0))
    info_f = fused.update(batch, torch.Generator().manual_seed(0))
    assert list(info_f) == list(info_p) and len(CALLS) == 1
    for k, v in info_p.items():
        torch.testing.assert_close(info_f[k], v, rtol=1e-5, atol=1e-6, msg=k)


@pytest.mark.parametrize("bound", [LOG_STD_MAX, LOG_STD_MIN])
def test_fused_update_with_log_stds_exactly_at_a_clamp_bound(bound):
    """A raw log-std exactly at a clamp bound on every row (first action dimension; the second inside): autograd's
    clamp passes the gradient at its bounds (inclusive), so the head's first row still learns. The first mean is
    near 1, so that at LOG_STD_MIN (std = exp(-20)) ``mean + std * eps`` rounds to ``mean``: the standardised
    pre-activation is exactly 0 and the log-density's 1 / std terms vanish instead of cancelling in float32."""
    plain, fused = _pair(act_dim=2, policy_std_reg=0.3)
    with torch.no_grad():
        for a in (plain, fused):
            a.policy.log_std_head.weight.zero_()
            a.policy.log_std_head.bias.copy_(torch.tensor([bound, -1.0]))
            a.policy.net.out.bias[0] = 1.0
    _check(plain, fused, _batch2(6), moment_atol=1e-5)
    assert (plain.policy.log_std_head.weight[0] != 0).all(), "the bound passes gradient to the head's first row"


def test_fused_update_draws_its_noise_in_the_agents_dtype_and_on_its_device():
    """Under other torch defaults (float64, the data-less meta device) the fused step still equals the plain step
    run under the usual ones: its two noise draws take the posterior's and the policy's dtype and device."""
    plain, fused = _pair()
    batch = _batch2(7, act_dim=1)
    _check(plain, fused, batch)  # creates the optimizer state under the usual defaults
    info_p = plain.update(batch, torch.Generator().manual_seed(11))
    old_dtype = torch.get_default_dtype()
    try:
        torch.set_default_dtype(torch.float64)
        torch.set_default_device("meta")
        info_f = fused.update(batch, torch.Generator().manual_seed(11))
    finally:
        torch.set_default_device(None)
        torch.set_default_dtype(old_dtype)
    for k, v in info_p.items():
        assert info_f[k].dtype == torch.float32 and info_f[k].device == CPU, k
        torch.testing.assert_close(info_f[k], v, rtol=1e-5, atol=1e-6, msg=k)
    for (name, p), q in zip(plain.named_parameters(), fused.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=name)
