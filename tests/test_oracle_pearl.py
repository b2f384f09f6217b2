"""What PearlAgent is made of, checked against its settings: the context size, seeded initialisation, optimizer
groups and learning rates, the frozen target, the prior, diagnostics, and the bf16 capability probe."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import metarelabel.agents.pearl as pearl_mod
from metarelabel.agents.pearl import PearlAgent, native_bf16
from metarelabel.config import AgentConfig
from tests.test_oracle_losses import _meta

CPU = torch.device("cpu")


def _cfg(**kw) -> AgentConfig:
    return AgentConfig(latent_dim=2, net_size=8, n_layers=1, encoder_hidden=(8,), **kw)


def test_context_carries_next_obs_when_configured():
    agent = PearlAgent(2, 1, _cfg(use_next_obs_in_context=True), CPU, torch.Generator().manual_seed(0))
    assert agent.ctx_dim == 2 + 1 + 1 + 2 and agent.encoder.hidden[0].in_features == 6
    meta = _meta(3, 5, 0)
    with torch.no_grad():
        post = agent.infer(meta.context)
        ctx = torch.cat(
            [meta.context.obs, meta.context.action, meta.context.reward[..., None], meta.context.next_obs], -1
        )
        direct = agent.infer_posterior(ctx)
    torch.testing.assert_close(post.mean, direct.mean)
    plain = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(0))
    assert plain.ctx_dim == 4


def test_every_weight_comes_from_the_explicit_generator():
    torch.manual_seed(1)
    a = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(5))
    torch.manual_seed(2)  # the global RNG must not matter
    b = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(5))
    for (name, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(p, q, msg=name)
    c = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(6))
    for net in ("encoder", "policy", "qf", "vf"):
        pa, pc = (torch.cat([p.flatten() for p in getattr(x, net).parameters()]) for x in (a, c))
        assert not torch.equal(pa, pc), f"{net} ignores the generator"


def test_target_starts_as_the_value_network_and_is_frozen():
    agent = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(0))
    for p, q in zip(agent.target_vf.parameters(), agent.vf.parameters(), strict=True):
        torch.testing.assert_close(p, q)
        assert not p.requires_grad
    assert all(p.requires_grad for p in agent.vf.parameters())


def test_optimizer_groups_have_the_configured_learning_rates_and_fused_adam():
    cfg = _cfg(context_lr=1e-4, qf_lr=2e-4, policy_lr=3e-4, vf_lr=4e-4)
    agent = PearlAgent(2, 1, cfg, CPU, torch.Generator().manual_seed(0))
    for optim, nets, lrs in (
        (agent.critic_optim, (agent.encoder, agent.qf), (1e-4, 2e-4)),
        (agent.actor_optim, (agent.policy, agent.vf), (3e-4, 4e-4)),
    ):
        assert [g["lr"] for g in optim.param_groups] == list(lrs)
        for g, net in zip(optim.param_groups, nets, strict=True):
            assert [id(p) for p in g["params"]] == [id(p) for p in net.parameters()]
        assert optim.defaults["fused"] is True  # one kernel per step on CPU and CUDA


def test_prior_is_the_unit_gaussian():
    agent = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(0))
    p = agent.prior(3)
    np.testing.assert_array_equal(p.mean.numpy(), np.zeros((3, 2)))
    np.testing.assert_array_equal(p.var.numpy(), np.ones((3, 2)))


def test_update_reports_the_mean_absolute_latent_mean():
    agent = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(0))
    meta = _meta(3, 6, 3)
    with torch.no_grad():
        mean = agent.infer(meta.context).mean.numpy()
    info = agent.update(meta, torch.Generator().manual_seed(0))
    np.testing.assert_allclose(float(info["train/z_mean"]), np.abs(mean).mean(), rtol=1e-5)


def test_bf16_warning_only_for_bf16_without_native_support(monkeypatch):
    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        PearlAgent(2, 1, _cfg(precision="fp32"), CPU, torch.Generator().manual_seed(0))
    with pytest.warns(UserWarning) as rec:
        PearlAgent(2, 1, _cfg(precision="bf16"), CPU, torch.Generator().manual_seed(0))
    (w,) = rec
    assert str(w.message).startswith("agent.precision=bf16: cpu has no native bf16 matmul")
    assert str(w.message).endswith("so bf16 is emulated and slower than fp32")
    assert w.filename != pearl_mod.__file__, "the warning points at the caller that built the agent"
    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        PearlAgent(2, 1, _cfg(precision="bf16"), CPU, torch.Generator().manual_seed(0))


@pytest.mark.parametrize(("avx512", "amx", "want"), [(False, False, False), (True, False, True), (False, True, True)])
def test_native_bf16_on_cpu_reads_the_cpu_features(monkeypatch, avx512, amx, want):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    assert native_bf16(torch.device("cpu")) is want


def test_native_bf16_on_cuda_excludes_emulation_and_other_devices_are_false(monkeypatch):
    seen = []

    def probe(including_emulation=True):
        seen.append(including_emulation)
        return "answer"

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", probe)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert native_bf16(torch.device("cuda")) == "answer" and seen == [False]
    assert native_bf16(torch.device("meta")) is False


def test_online_belief_with_next_obs_encodes_the_next_states_too():
    """With ``use_next_obs_in_context`` the running belief encodes (s, a, r, s'), like batch inference."""
    agent = PearlAgent(2, 1, _cfg(use_next_obs_in_context=True), CPU, torch.Generator().manual_seed(0))
    meta = _meta(3, 5, 0)
    belief = agent.online_belief(3)
    belief.observe(meta.context, torch.ones(3, 5, dtype=torch.bool))
    with torch.no_grad():
        ctx = torch.cat(
            [meta.context.obs, meta.context.action, meta.context.reward[..., None], meta.context.next_obs], -1
        )
        direct = agent.infer_posterior(ctx)
    torch.testing.assert_close(belief.current().mean, direct.mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(belief.current().var, direct.var, rtol=1e-5, atol=1e-7)


def test_act_samples_from_the_given_generator_and_keeps_leading_axes():
    """The sampled action comes from the caller's generator (the global RNG neither used nor consumed), and
    ``[T, N, ...]`` inputs give the same actions as their ``[T * N, ...]`` rows."""
    agent = PearlAgent(2, 1, _cfg(), CPU, torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(7)
    obs, z = torch.randn(3, 4, 2, generator=g), torch.randn(3, 4, 2, generator=g)
    torch.manual_seed(1)
    state = torch.get_rng_state()
    a = agent.act(obs, z, generator=torch.Generator().manual_seed(3))
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(2)
    b = agent.act(obs, z, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a.action, b.action)
    flat = agent.act(obs.reshape(12, 2), z.reshape(12, 2), generator=torch.Generator().manual_seed(3))
    assert a.action.shape == (3, 4, 1) and a.log_prob.shape == (3, 4)
    torch.testing.assert_close(a.action.reshape(12, 1), flat.action)
    torch.testing.assert_close(a.log_prob.reshape(12), flat.log_prob)
    other = agent.act(obs, z, generator=torch.Generator().manual_seed(4))
    assert not torch.allclose(a.action, other.action)
