"""Oracle tests of PEARL's math: posterior, KL, policy log-probability, ensemble Q, and gradient routing."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from metarelabel.agents.base import Agent
from metarelabel.agents.networks import LOG_STD_MAX, LOG_STD_MIN, MLP, EnsembleMLP, TanhGaussianPolicy, hidden_bound
from metarelabel.agents.pearl import PearlAgent
from metarelabel.agents.posterior import OnlinePosterior, Posterior, encode_posterior, product_of_gaussians
from metarelabel.config import AgentConfig
from metarelabel.data.types import TorchMetaBatch, TorchTransitions


def test_product_of_two_gaussians_closed_form():
    # N(1, 1) * N(3, 1) = N(2, 1/2); N(0, 4) * N(2, 1) -> var 4/5, mean (0/4 + 2/1) * 4/5 = 1.6
    mu = torch.tensor([[[1.0], [3.0]], [[0.0], [2.0]]])
    var = torch.tensor([[[1.0], [1.0]], [[4.0], [1.0]]])
    post = product_of_gaussians(mu, var)
    torch.testing.assert_close(post.mean, torch.tensor([[2.0], [1.6]]))
    torch.testing.assert_close(post.var, torch.tensor([[0.5], [0.8]]))


def test_product_matches_per_task_loop():
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(5, 7, 3, generator=g)
    var = torch.rand(5, 7, 3, generator=g) + 0.1
    post = product_of_gaussians(mu, var)
    for t in range(5):  # the reference's per-task Python loop, written independently
        prec = (1.0 / var[t]).sum(0)
        torch.testing.assert_close(post.var[t], 1.0 / prec)
        torch.testing.assert_close(post.mean[t], (mu[t] / var[t]).sum(0) / prec)


def test_mask_ignores_factors_and_empty_is_prior():
    mu = torch.tensor([[[1.0], [100.0]], [[5.0], [5.0]]])
    var = torch.ones(2, 2, 1)
    mask = torch.tensor([[True, False], [False, False]])
    post = product_of_gaussians(mu, var, mask)
    torch.testing.assert_close(post.mean, torch.tensor([[1.0], [0.0]]))
    torch.testing.assert_close(post.var, torch.tensor([[1.0], [1.0]]))


def test_kl_to_unit_matches_torch_distributions():
    g = torch.Generator().manual_seed(1)
    mean, var = torch.randn(4, 5, generator=g), torch.rand(4, 5, generator=g) + 0.05
    ours = Posterior(mean, var).kl_to_unit()
    ref = kl_divergence(Normal(mean, var.sqrt()), Normal(torch.zeros(4, 5), torch.ones(4, 5))).sum(-1)
    torch.testing.assert_close(ours, ref)
    assert float(Posterior(torch.zeros(1, 3), torch.ones(1, 3)).kl_to_unit()) == 0.0


def test_online_posterior_equals_batch_product():
    g = torch.Generator().manual_seed(2)
    out = torch.randn(3, 12, 4, generator=g)  # latent 2, IB
    mask = torch.rand(3, 12, generator=g) > 0.3
    full = product_of_gaussians(out[..., :2], torch.nn.functional.softplus(out[..., 2:]), mask)
    online = OnlinePosterior(3, 2, True, torch.device("cpu"))
    online.add(out[:, :5], mask[:, :5])
    online.add(out[:, 5:], mask[:, 5:])
    torch.testing.assert_close(online.posterior().mean, full.mean)
    torch.testing.assert_close(online.posterior().var, full.var)


def test_no_bottleneck_is_mean_embedding():
    out = torch.arange(12.0).reshape(1, 4, 3)
    post = encode_posterior(out, 3, information_bottleneck=False)
    torch.testing.assert_close(post.mean, out.mean(1))
    torch.testing.assert_close(post.sample(), out.mean(1))


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    g = torch.Generator().manual_seed(3)
    pol = TanhGaussianPolicy(4, 2, [16, 16], g)
    x = torch.randn(64, 4, generator=g)
    out = pol(x, generator=g)
    base = Normal(out.mean, out.log_std.exp())
    ref = (base.log_prob(out.pre_tanh) - torch.log(1 - torch.tanh(out.pre_tanh) ** 2 + 1e-6)).sum(-1)
    torch.testing.assert_close(out.log_prob, ref, rtol=1e-5, atol=1e-5)
    assert out.action.abs().max() < 1.0
    det = pol(x, deterministic=True)
    torch.testing.assert_close(det.action, torch.tanh(det.mean))


def test_ensemble_equals_independent_mlps():
    g = torch.Generator().manual_seed(4)
    ens = EnsembleMLP(2, 6, 1, [8, 8], g)
    x = torch.randn(10, 6, generator=g)
    y = ens(x)
    for m in range(2):
        h = x
        for i in range(3):
            h = h @ ens.weights[i][m] + ens.biases[i][m]
            if i < 2:
                h = torch.relu(h)
        torch.testing.assert_close(y[m], h)
    # rlkit init: hidden biases 0.1, output layer within +-3e-3
    assert torch.all(ens.biases[0] == 0.1)
    assert ens.weights[-1].abs().max() <= 3e-3


def test_mlp_init_bounds():
    m = MLP(10, 3, [20], torch.Generator().manual_seed(0))
    assert m.hidden[0].weight.abs().max() <= 1 / math.sqrt(10)
    assert torch.all(m.hidden[0].bias == 0.1)
    assert m.out.weight.abs().max() <= 3e-3


def _batch(t: int, b: int, obs_dim: int, act_dim: int, seed: int) -> TorchTransitions:
    g = torch.Generator().manual_seed(seed)
    return TorchTransitions(
        obs=torch.randn(t, b, obs_dim, generator=g),
        action=torch.rand(t, b, act_dim, generator=g) * 2 - 1,
        reward=torch.randn(t, b, generator=g),
        next_obs=torch.randn(t, b, obs_dim, generator=g),
        terminated=torch.zeros(t, b),
        truncated=torch.zeros(t, b),
        log_prob=torch.zeros(t, b),
        pre_tanh=torch.randn(t, b, act_dim, generator=g),
    )


def _meta(rl: TorchTransitions, ctx: TorchTransitions) -> TorchMetaBatch:
    t = rl.reward.shape[0]
    return TorchMetaBatch(torch.arange(t), torch.zeros(t, 2), torch.zeros(t, dtype=torch.bool), rl, ctx)


def _small_agent(**kw) -> PearlAgent:
    cfg = AgentConfig(latent_dim=3, net_size=16, n_layers=2, encoder_hidden=(16,), **kw)
    return PearlAgent(2, 2, cfg, torch.device("cpu"), torch.Generator().manual_seed(0))


def test_encoder_gradients_come_from_critic_and_kl_only(monkeypatch):
    """Zero the critic and KL losses: the encoder must then receive exactly zero gradient."""
    import metarelabel.agents.pearl as pearl_mod

    agent = _small_agent()
    rl, ctx = _batch(4, 8, 2, 2, 0), _batch(4, 8, 2, 2, 1)
    enc_before = [p.detach().clone() for p in agent.encoder.parameters()]
    grads: dict[str, list[torch.Tensor | None]] = {}
    real_step = pearl_mod.adam_step

    def record_step(optim):  # the agent's Adam steps (agents/adam.py): the critic's sees the encoder's gradients
        if optim is agent.critic_optim:
            grads["enc"] = [None if p.grad is None else p.grad.clone() for p in agent.encoder.parameters()]
        return real_step(optim)

    monkeypatch.setattr(pearl_mod, "adam_step", record_step)
    real_critic, real_kl = pearl_mod.critic_loss, pearl_mod.kl_loss
    monkeypatch.setattr(pearl_mod, "critic_loss", lambda *a: (real_critic(*a)[0] * 0.0, real_critic(*a)[1]))
    monkeypatch.setattr(pearl_mod, "kl_loss", lambda *a: (real_kl(*a)[0] * 0.0, real_kl(*a)[1]))
    agent.update(_meta(rl, ctx), torch.Generator().manual_seed(0))
    assert all(g is not None and torch.count_nonzero(g) == 0 for g in grads["enc"])
    # the actor/value losses ran and changed the policy, yet the encoder did not move
    for p, q in zip(agent.encoder.parameters(), enc_before, strict=True):
        torch.testing.assert_close(p.detach(), q)

    # with the real losses the encoder gets non-zero gradients
    monkeypatch.setattr(pearl_mod, "critic_loss", real_critic)
    monkeypatch.setattr(pearl_mod, "kl_loss", real_kl)
    grads.clear()
    agent.update(_meta(rl, ctx), torch.Generator().manual_seed(0))
    assert any(torch.count_nonzero(g) > 0 for g in grads["enc"] if g is not None)


def test_actor_loss_leaves_no_q_gradient():
    agent = _small_agent()
    rl, ctx = _batch(2, 8, 2, 2, 0), _batch(2, 8, 2, 2, 1)
    agent.update(_meta(rl, ctx), torch.Generator().manual_seed(0))
    # after update() the last backward was the actor/value one: Q grads are those of the critic step, unchanged
    q_grads = [p.grad.clone() for p in agent.qf.parameters()]
    from metarelabel.agents.losses import actor_value_loss, flatten

    z = torch.zeros(2, 3)
    fb = flatten(rl, z)
    out = agent.policy(torch.cat([fb.obs, fb.z], -1))
    loss, _ = actor_value_loss(out, agent.qf, agent.vf, fb.obs, fb.z, agent.cfg)
    loss.backward()
    for p, g in zip(agent.qf.parameters(), q_grads, strict=True):
        torch.testing.assert_close(p.grad, g)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.policy.parameters())


def test_critic_target_closed_form():
    """y = reward_scale * r + (1 - d) * gamma * V_target(s'): check against a hand-built target."""
    from metarelabel.agents.losses import critic_loss, flatten

    agent = _small_agent(reward_scale=7.0, discount=0.5)
    rl = _batch(1, 4, 2, 2, 5)
    rl = TorchTransitions(**{**rl.__dict__, "terminated": torch.tensor([[0.0, 1.0, 0.0, 1.0]])})
    z = torch.zeros(1, 3)
    fb = flatten(rl, z)
    loss, _ = critic_loss(agent.qf, agent.target_vf, fb, agent.cfg)
    v_next = agent.target_vf(torch.cat([fb.next_obs, fb.z], -1)).squeeze(-1).detach()
    y = 7.0 * fb.reward + (1 - fb.terminated) * 0.5 * v_next
    q = agent.qf(torch.cat([fb.obs, fb.action, fb.z], -1)).squeeze(-1).detach()
    expected = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()
    torch.testing.assert_close(loss.detach(), expected)


@pytest.mark.parametrize("ib", [True, False])
def test_update_runs_and_target_moves(ib):
    agent = _small_agent(use_information_bottleneck=ib, soft_target_tau=0.5)
    before = [p.clone() for p in agent.target_vf.parameters()]
    info = agent.update(_meta(_batch(3, 8, 2, 2, 0), _batch(3, 16, 2, 2, 1)), torch.Generator().manual_seed(0))
    assert all(np.isfinite(float(v)) for v in info.values())
    assert ("train/kl_div" in info) == ib
    for p, q, v in zip(agent.target_vf.parameters(), before, agent.vf.parameters(), strict=True):
        torch.testing.assert_close(p, 0.5 * q + 0.5 * v.detach())


def test_bf16_update_matches_fp32_and_keeps_fp32_state():
    """bf16 autocast: the matmuls run in bf16 (the losses differ from fp32's, but by bf16 rounding only), while
    weights, optimizer state and every returned diagnostic stay fp32."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # this CPU may have no native bf16
        agents = {p: _small_agent(precision=p) for p in ("fp32", "bf16")}
    seen: dict[str, set[torch.dtype]] = {p: set() for p in agents}
    for p, a in agents.items():
        a.qf.register_forward_hook(lambda m, i, out, p=p: seen[p].add(out.dtype))
    infos = {}
    for p, a in agents.items():
        infos[p] = a.update(_meta(_batch(3, 8, 2, 2, 0), _batch(3, 16, 2, 2, 1)), torch.Generator().manual_seed(0))
    assert seen == {"fp32": {torch.float32}, "bf16": {torch.float32}}  # networks hand fp32 to the losses
    for k, v in infos["fp32"].items():
        b = infos["bf16"][k]
        assert b.dtype == torch.float32
        torch.testing.assert_close(b, v, rtol=0.05, atol=0.05, msg=k)
    assert any(not torch.equal(infos["bf16"][k], v) for k, v in infos["fp32"].items()), "autocast had no effect"
    a = agents["bf16"]
    assert all(p.dtype == torch.float32 for p in a.parameters())
    assert all(t.dtype == torch.float32 for s in a.critic_optim.state.values() for t in s.values() if t.ndim)


def test_bf16_warns_without_native_support(monkeypatch):
    import metarelabel.agents.pearl as pearl_mod

    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: False)
    with pytest.warns(UserWarning, match="emulated"):
        _small_agent(precision="bf16")


def test_policy_log_prob_matches_an_independent_formula_and_the_sampling_path():
    """log pi(tanh(u) | x) = sum_i [log N(u_i; mu_i, sigma_i) - log(1 - tanh(u_i)^2 + 1e-6)] (rlkit's epsilon),
    computed here with torch.distributions, against ``log_prob``; and ``log_prob`` of the sampled pre-tanh action
    equals the log-probability the sampling path reported."""
    agent = _small_agent()
    g = torch.Generator().manual_seed(3)
    obs, z = torch.randn(64, 2, generator=g), torch.randn(64, 3, generator=g)
    x = torch.cat([obs, z], -1)
    out = agent.policy(x, generator=g)
    with torch.no_grad():
        torch.testing.assert_close(agent.log_prob(obs, z, out.pre_tanh), out.log_prob)
        u = (2.0 * torch.randn(64, 2, generator=g)).clamp(-3, 3)  # away from u = 0 and from float32 saturation
        mean, log_std = (t.double() for t in agent.policy.distribution(x))
        normal = torch.distributions.Normal(mean, log_std.exp())
        ud = u.double()
        expected = (normal.log_prob(ud) - torch.log(1 - torch.tanh(ud) ** 2 + 1e-6)).sum(-1)
        torch.testing.assert_close(agent.log_prob(obs, z, u).double(), expected, rtol=1e-5, atol=1e-5)
        far = torch.full((64, 2), 20.0)  # tanh(20) is exactly 1 in float32: atanh of the stored action would be inf
        assert (torch.tanh(far) == 1).all() and torch.isfinite(agent.log_prob(obs, z, far)).all()


def test_act_returns_the_pre_tanh_action_it_squashed():
    agent = _small_agent()
    obs, z = torch.randn(16, 2), torch.randn(16, 3)
    sampled = agent.act(obs, z, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(torch.tanh(sampled.pre_tanh), sampled.action)
    torch.testing.assert_close(agent.log_prob(obs, z, sampled.pre_tanh), sampled.log_prob)
    mean = agent.act(obs, z, deterministic=True)
    torch.testing.assert_close(mean.pre_tanh, agent.policy.distribution(torch.cat([obs, z], -1))[0])
    assert torch.count_nonzero(mean.log_prob) == 0


def test_critic_loss_weight_and_bootstrap_closed_form():
    """Rows with a finite ``bootstrap`` b use it in place of V_target(s'): y = scale*r + (1-d)*gamma*b; the loss is
    the weighted mean sum_twin mean_rows(w * (Q - y)^2). Oracle written from the formula, not from the code."""
    from metarelabel.agents.losses import critic_loss, flatten

    agent = _small_agent(reward_scale=3.0, discount=0.5)
    rl = _batch(1, 4, 2, 2, 7)
    boot = torch.tensor([[float("nan"), 2.0, -1.0, float("nan")]])
    w = torch.tensor([[1.0, 0.5, 2.0, 0.0]])
    term = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    rl = TorchTransitions(**{**rl.__dict__, "terminated": term, "bootstrap": boot, "weight": w})
    fb = flatten(rl, torch.zeros(1, 3))
    loss, info = critic_loss(agent.qf, agent.target_vf, fb, agent.cfg)
    with torch.no_grad():
        v_next = agent.target_vf(torch.cat([fb.next_obs, fb.z], -1)).squeeze(-1)
        q = agent.qf(torch.cat([fb.obs, fb.action, fb.z], -1)).squeeze(-1)
    r = fb.reward
    y = torch.stack(
        [
            3.0 * r[0] + 0.5 * v_next[0],  # no bootstrap given: the critic's own
            3.0 * r[1] + 0.5 * 2.0,  # bootstrap replaces V_target(s')
            3.0 * r[2],  # terminal: no bootstrap at all
            3.0 * r[3] + 0.5 * v_next[3],
        ]
    )
    weights = torch.tensor([1.0, 0.5, 2.0, 0.0])
    expected = sum((weights * (q[i] - y) ** 2).mean() for i in range(2))
    torch.testing.assert_close(loss.detach(), expected)
    torch.testing.assert_close(info["train/bootstrap_share"], torch.tensor(0.5))
    torch.testing.assert_close(info["train/weight_mean"], torch.tensor(0.875))
    # without the optional fields the diagnostics do not appear (PEARL's columns are unchanged)
    plain = flatten(_batch(1, 4, 2, 2, 7), torch.zeros(1, 3))
    assert set(critic_loss(agent.qf, agent.target_vf, plain, agent.cfg)[1]) == {"train/qf_loss", "train/q_mean"}


def test_online_belief_equals_batch_inference_on_the_same_context():
    """PEARL's running product over trajectories gives the same posterior as encoding all context at once."""
    agent = _small_agent()
    a, b = _batch(3, 5, 2, 2, 0), _batch(3, 7, 2, 2, 1)
    belief = agent.online_belief(3)
    prior = belief.current()
    torch.testing.assert_close(prior.mean, torch.zeros(3, 3))
    torch.testing.assert_close(prior.var, torch.ones(3, 3))
    with torch.no_grad():
        belief.observe(a, torch.ones(3, 5, dtype=torch.bool))
        belief.observe(b, torch.ones(3, 7, dtype=torch.bool))
        both = TorchTransitions(
            **{
                f: torch.cat([getattr(a, f), getattr(b, f)], 1)
                for f in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")
            }
        )
        batch = agent.infer(both)
    torch.testing.assert_close(belief.current().mean, batch.mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(belief.current().var, batch.var, rtol=1e-5, atol=1e-7)


def test_full_state_round_trip_restores_networks_and_optimizers():
    a = _small_agent()
    b = PearlAgent(2, 2, a.cfg, torch.device("cpu"), torch.Generator().manual_seed(99))  # other initial weights
    a.update(_meta(_batch(2, 8, 2, 2, 0), _batch(2, 8, 2, 2, 1)), torch.Generator().manual_seed(0))
    b.load_full_state(copy.deepcopy(a.full_state()))  # as through a checkpoint file (no shared tensors)
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    batch = _meta(_batch(2, 8, 2, 2, 2), _batch(2, 8, 2, 2, 3))
    ia = a.update(batch, torch.Generator().manual_seed(1))
    ib = b.update(batch, torch.Generator().manual_seed(1))
    for k in ia:
        torch.testing.assert_close(ia[k], ib[k])


@pytest.mark.parametrize(("init", "first_bound"), [("rlkit", 1 / math.sqrt(200)), ("fan_in", 1 / math.sqrt(5))])
def test_init_hidden_bounds_follow_rlkit_or_fan_in(init, first_bound):
    """rlkit's fanin_init takes size[0] of an nn.Linear weight ([out, in]): bound 1/sqrt(out) = 0.0707 for a 5-input,
    200-unit layer; "fan_in" gives 1/sqrt(in) = 0.447. Output layers stay +-3e-3, policy heads +-1e-3, in both."""
    assert first_bound == pytest.approx({"rlkit": 0.0707, "fan_in": 0.4472}[init], abs=1e-4)

    def near_bound(w: torch.Tensor, bound: float) -> None:  # U(-b, b): max |w| <= b, and close to b for 1000+ draws
        m = float(w.detach().abs().max())
        assert 0.98 * bound < m <= bound

    # PEARL's encoder on the point robot: context (s, a, r) = 5 inputs, 3 x 200 hidden units
    agent = PearlAgent(2, 2, AgentConfig(init=init), torch.device("cpu"), torch.Generator().manual_seed(0))
    near_bound(agent.encoder.hidden[0].weight, first_bound)
    near_bound(agent.encoder.hidden[1].weight, 1 / math.sqrt(200))  # 200 -> 200: the same bound in both schemes
    assert torch.all(agent.encoder.hidden[0].bias == 0.1)
    assert agent.encoder.out.weight.abs().max() <= 3e-3 and agent.encoder.out.bias.abs().max() <= 3e-3
    near_bound(agent.encoder.out.weight, 3e-3)
    # the 300-unit nets: input obs + z = 7 (policy, V) and obs + action + z = 9 (twin Q)
    policy_bound = {"rlkit": 1 / math.sqrt(300), "fan_in": 1 / math.sqrt(7)}[init]
    near_bound(agent.policy.net.hidden[0].weight, policy_bound)
    near_bound(agent.vf.hidden[0].weight, policy_bound)
    near_bound(agent.qf.weights[0], {"rlkit": 1 / math.sqrt(300), "fan_in": 1 / math.sqrt(9)}[init])
    assert torch.all(agent.qf.biases[0] == 0.1)
    for head in (agent.policy.net.out, agent.policy.log_std_head):
        near_bound(head.weight, 1e-3)
        assert head.bias.abs().max() <= 1e-3
    near_bound(agent.qf.weights[-1], 3e-3)
    near_bound(agent.vf.out.weight, 3e-3)
    torch.testing.assert_close(agent.target_vf.hidden[0].weight, agent.vf.hidden[0].weight)

    # the building blocks directly: a 5-input 200-unit first layer
    g = torch.Generator().manual_seed(1)
    near_bound(MLP(5, 10, [200, 200], g, init=init).hidden[0].weight, first_bound)
    ens = EnsembleMLP(2, 5, 1, [200, 200], g, init=init)
    for m in range(2):
        near_bound(ens.weights[0][m], first_bound)
    pol = TanhGaussianPolicy(5, 2, [200, 200], g, init=init)
    near_bound(pol.net.hidden[0].weight, first_bound)
    assert pol.net.out.weight.abs().max() <= 1e-3 and pol.log_std_head.weight.abs().max() <= 1e-3


def test_init_default_is_rlkit_and_schemes_draw_the_same_numbers():
    """The default is the reference's; the schemes differ only in scale (same draws, same order)."""
    assert AgentConfig().init == "rlkit"
    a = MLP(5, 3, [200], torch.Generator().manual_seed(0))
    b = MLP(5, 3, [200], torch.Generator().manual_seed(0), init="fan_in")
    torch.testing.assert_close(a.hidden[0].weight * math.sqrt(200), b.hidden[0].weight * math.sqrt(5))
    torch.testing.assert_close(a.out.weight, b.out.weight)


def test_hidden_bound_refuses_an_unknown_scheme_by_name():
    with pytest.raises(ValueError, match=r"init must be 'rlkit' or 'fan_in', got 'xavier'"):
        hidden_bound(5, 200, "xavier")  # type: ignore[arg-type]


def test_ensemble_parameter_shapes_and_members_without_hidden_layers():
    """Weights [E, in, out] and biases [E, 1, out], one bias per member and unit (checkpoints hold these shapes);
    with no hidden layer each member is one affine map, here with 3 outputs so a shared bias would show."""
    g = torch.Generator().manual_seed(5)
    ens = EnsembleMLP(2, 6, 3, [8], g)
    assert ens.n_members == 2
    assert [tuple(w.shape) for w in ens.weights] == [(2, 6, 8), (2, 8, 3)]
    assert [tuple(b.shape) for b in ens.biases] == [(2, 1, 8), (2, 1, 3)]
    flat = EnsembleMLP(2, 4, 3, [], g)
    with torch.no_grad():
        flat.biases[0].copy_(torch.arange(6.0).reshape(2, 1, 3))
    x = torch.randn(5, 4, generator=g)
    y = flat(x)
    assert y.shape == (2, 5, 3)
    w = flat.weights[0].detach()
    for m in range(2):
        ref = [
            [sum(float(x[n, i]) * float(w[m, i, o]) for i in range(4)) + 3 * m + o for o in range(3)] for n in range(5)
        ]
        torch.testing.assert_close(y[m], torch.tensor(ref))


@pytest.mark.parametrize("hidden", [[], [4, 6, 8]])
def test_policy_heads_read_the_last_hidden_layer(hidden):
    """The mean and log-std heads take the last hidden layer's width (the input's with no hidden layer)."""
    g = torch.Generator().manual_seed(6)
    pol = TanhGaussianPolicy(3, 2, hidden, g)
    assert pol.log_std_head.in_features == (hidden[-1] if hidden else 3)
    out = pol(torch.randn(7, 3, generator=g), generator=g)
    assert out.action.shape == (7, 2) and out.log_prob.shape == (7,)


def test_policy_samples_by_default_as_mean_plus_std_times_its_generators_noise():
    """Reparameterisation by hand: pre_tanh = mean + exp(log_std) * eps, eps the generator's standard normals
    (the global RNG plays no part), or the given eps."""
    g = torch.Generator().manual_seed(7)
    pol = TanhGaussianPolicy(4, 2, [16], g)
    x = torch.randn(6, 4, generator=g)
    mean, log_std = pol.distribution(x)
    eps = torch.randn(6, 2, generator=torch.Generator().manual_seed(11))
    torch.manual_seed(123)
    out = pol(x, generator=torch.Generator().manual_seed(11))  # deterministic left at its default
    expect = mean + log_std.exp() * eps
    torch.testing.assert_close(out.pre_tanh, expect)
    torch.testing.assert_close(out.action, torch.tanh(expect))
    given = torch.full((6, 2), 0.5)
    torch.testing.assert_close(pol(x, eps=given).pre_tanh, mean + log_std.exp() * 0.5)
    assert not torch.allclose(pol(x, eps=given).pre_tanh, mean - log_std.exp() * 0.5)


def test_log_std_is_clamped_to_its_bounds():
    g = torch.Generator().manual_seed(8)
    pol = TanhGaussianPolicy(3, 2, [5], g)
    with torch.no_grad():
        pol.log_std_head.weight.zero_()
        pol.log_std_head.bias.copy_(torch.tensor([50.0, -50.0]))
    _, log_std = pol.distribution(torch.randn(4, 3, generator=g))
    assert torch.all(log_std[:, 0] == LOG_STD_MAX) and torch.all(log_std[:, 1] == LOG_STD_MIN)
    assert (LOG_STD_MIN, LOG_STD_MAX) == (-20.0, 2.0)


class _TinyAgent(Agent):
    """A minimal concrete agent with two networks and two optimizers, for the base class's defaults."""

    optimizer_names = ("opt_a", "opt_b")
    config_class = dict

    def __init__(self, obs_dim, action_dim, cfg, device, generator=None):
        super().__init__()
        self.obs_dim, self.action_dim, self.latent_dim, self.device, self.cfg = obs_dim, action_dim, 1, device, cfg
        torch.manual_seed(cfg["seed"])
        self.a, self.b = torch.nn.Linear(obs_dim, 2), torch.nn.Linear(2, action_dim)
        self.opt_a = torch.optim.Adam(self.a.parameters(), lr=cfg["lr"])
        self.opt_b = torch.optim.Adam(self.b.parameters(), lr=cfg["lr"] * 2)

    def step(self, x):
        self.opt_a.zero_grad()
        self.opt_b.zero_grad()
        self.b(self.a(x)).pow(2).sum().backward()
        self.opt_a.step()
        self.opt_b.step()

    def _unused(self, *args, **kwargs):
        raise AssertionError("not used by these tests")

    prior = infer = online_belief = act = log_prob = update = _unused


def _tiny(seed: int) -> _TinyAgent:
    return _TinyAgent.build(3, 2, {"lr": 0.1, "seed": seed}, torch.device("cpu"))


def test_agent_base_checkpoints_networks_and_every_named_optimizer():
    agent = _tiny(0)
    assert (agent.obs_dim, agent.action_dim, agent.cfg["lr"], agent.device.type) == (3, 2, 0.1, "cpu")
    x = torch.arange(6.0).reshape(2, 3)
    for _ in range(2):
        agent.step(x)
    state = agent.full_state()
    assert set(state) == {"modules", "opt_a", "opt_b"}
    assert state["opt_b"]["param_groups"][0]["lr"] == 0.2 and state["opt_a"]["state"][0]["step"] == 2
    other = _tiny(1)
    other.step(-x)  # its own optimizer state, which loading must replace
    other.load_full_state(copy.deepcopy(state))
    for p, q in zip(agent.parameters(), other.parameters(), strict=True):
        assert torch.equal(p, q)
    for n in ("opt_a", "opt_b"):
        mine, theirs = getattr(agent, n).state_dict()["state"], getattr(other, n).state_dict()["state"]
        assert mine.keys() == theirs.keys()
        for k in mine:
            assert torch.equal(mine[k]["exp_avg"], theirs[k]["exp_avg"]) and mine[k]["step"] == theirs[k]["step"]
    # the same next step from the restored agent
    agent.step(x)
    other.step(x)
    for p, q in zip(agent.parameters(), other.parameters(), strict=True):
        assert torch.equal(p, q)


def test_agent_base_load_weights_advance_and_adapt_defaults():
    agent, fresh = _tiny(0), _tiny(1)
    agent.step(torch.ones(1, 3))
    fresh.load_weights(agent.full_state())  # the networks only
    assert all(torch.equal(p, q) for p, q in zip(agent.parameters(), fresh.parameters(), strict=True))
    assert fresh.opt_a.state_dict()["state"] == {}
    z = torch.randn(4, 1)
    assert agent.advance(z, torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4)) is z
    with pytest.raises(NotImplementedError, match="^_TinyAgent does not adapt by gradient steps$"):
        agent.adapt(None, None, None)
