"""MIER: oracle tests of the model's loss and inner loop, the meta-gradient, the SAC losses and the model relabeling,
against values computed independently (NumPy chain rule, finite differences, closed forms); then a model that
identifies a held-out task and a short end-to-end run."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from metarelabel.agents.base import Action
from metarelabel.agents.losses import FlatBatch, flatten
from metarelabel.agents.mier import MierAgent, MierConfig
from metarelabel.agents.networks import EnsembleMLP, TanhGaussianPolicy
from metarelabel.agents.sac_losses import policy_loss, temperature_loss, twin_q_loss, twin_q_target
from metarelabel.config.schema import ConfigError
from metarelabel.data.types import TorchMetaBatch, TorchTransitions
from metarelabel.models.mier_model import (
    ContextModel,
    MierModel,
    ModelBatch,
    clip_per_task,
    gaussian_nll,
    soft_bound_logvar,
)
from metarelabel.models.model_relabel import model_relabel


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a shared 2-core machine two threads make the second-order steps >10x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def softplus(x: np.ndarray) -> np.ndarray:
    return np.log1p(np.exp(x))


def np_soft_bound(raw, mx, mn):
    lv = mx - softplus(mx - raw)
    return mn + softplus(lv - mn)


def batch64(t: int, n: int, obs: int, act: int, seed: int) -> ModelBatch:
    g = torch.Generator().manual_seed(seed)

    def r(*s):
        return torch.randn(*s, generator=g, dtype=torch.float64)

    return ModelBatch(r(t, n, obs), r(t, n, act), r(t, n), r(t, n, obs))


# --------------------------------------------------------------------------------------------- model loss


def test_gaussian_nll_with_soft_logvar_bounds_matches_closed_form():
    rng = np.random.default_rng(0)
    t, n, obs = 2, 5, 3
    d = 1 + obs
    mean, raw, y = rng.normal(size=(t, n, d)), rng.normal(scale=4.0, size=(t, n, d)), rng.normal(size=(t, n, d))
    mx, mn = rng.uniform(0.0, 1.0, d), rng.uniform(-3.0, -1.0, d)
    lv = np_soft_bound(raw, mx, mn)
    per = (mean - y) ** 2 * np.exp(-lv) + lv
    expected = per[..., :1].mean((1, 2)) + per[..., 1:].mean((1, 2))  # reward head + state head, equal weights
    got_lv = soft_bound_logvar(torch.tensor(raw), torch.tensor(mx), torch.tensor(mn))
    np.testing.assert_allclose(got_lv.numpy(), lv, rtol=1e-12)
    got = gaussian_nll(torch.tensor(mean), got_lv, torch.tensor(y), (1, obs))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)
    # the mask averages over the valid rows only
    mask = np.array([[1, 1, 0, 0, 1], [1, 0, 0, 0, 0]], float)
    exp_m = sum((per[..., s].mean(-1) * mask).sum(1) / mask.sum(1) for s in (slice(0, 1), slice(1, d)))
    got_m = gaussian_nll(torch.tensor(mean), got_lv, torch.tensor(y), (1, obs), torch.tensor(mask))
    np.testing.assert_allclose(got_m.numpy(), exp_m, rtol=1e-12)
    # the soft bounds hold for extreme inputs
    ext = soft_bound_logvar(torch.tensor([-1e3, 1e3]), torch.tensor(0.5), torch.tensor(-10.0))
    # (the lower clamp lifts the upper one by at most softplus(min - max) = 2.8e-5, as PETS's)
    assert -10.0 <= float(ext[0]) < -9.9 and 0.4 < float(ext[1]) <= 0.5 + 3e-5


def test_model_loss_targets_are_reward_and_state_change_and_penalty_is_pets():
    m = ContextModel(2, 1, 3, (4,), generator=torch.Generator().manual_seed(0))
    obs, nxt, r = torch.tensor([[[1.0, 2.0]]]), torch.tensor([[[1.5, 1.0]]]), torch.tensor([[7.0]])
    np.testing.assert_allclose(m.targets(obs, r, nxt).numpy(), [[[7.0, 0.5, -1.0]]])
    with torch.no_grad():
        m.max_logvar.copy_(torch.tensor([0.5, 1.0, 2.0]))
        m.min_logvar.copy_(torch.tensor([-10.0, -5.0, -1.0]))
    assert float(m.bound_penalty(0.01).detach()) == pytest.approx(0.01 * (3.5 - (-16.0)))


# --------------------------------------------------------------------------------------------- inner loop


def linearised_model(obs: int, act: int, c: int, hidden: int, seed: int) -> ContextModel:
    """A float64 one-hidden-layer model made linear: large hidden biases keep every leaky ReLU in its identity
    part, and log-variance bounds at +-60 make the soft bounds the identity to ~1e-26."""
    m = ContextModel(obs, act, c, (hidden,), generator=torch.Generator().manual_seed(seed)).double()
    with torch.no_grad():
        m.layers[0].bias.fill_(50.0)
        m.layers[1].weight.mul_(0.3)
        m.max_logvar.fill_(60.0)
        m.min_logvar.fill_(-60.0)
    return m


def hand_phi_gradient(m: ContextModel, b: ModelBatch, phi: np.ndarray) -> np.ndarray:
    """d NLL / d phi per task by the chain rule on the linear model out = W2 (W1 x + b1) + b2 (NumPy)."""
    w1, b1 = m.layers[0].weight.detach().numpy(), m.layers[0].bias.detach().numpy()
    w2, b2 = m.layers[1].weight.detach().numpy(), m.layers[1].bias.detach().numpy()
    obs, act, rew, nxt = (x.numpy() for x in (b.obs, b.action, b.reward, b.next_obs))
    t, n, od = obs.shape
    x = np.concatenate([obs, act, np.repeat(phi[:, None, :], n, 1)], -1)
    out = (x @ w1.T + b1) @ w2.T + b2
    d = 1 + od
    mu, lv = out[..., :d], out[..., d:]
    y = np.concatenate([rew[..., None], nxt - obs], -1)
    count = np.array([n * 1] + [n * od] * od, float)  # each head's mean runs over N rows and its dimensions
    dmu = 2 * (mu - y) * np.exp(-lv) / count
    dlv = (1 - (mu - y) ** 2 * np.exp(-lv)) / count
    a = w2 @ w1  # [2d, in]
    cols = slice(od + act.shape[-1], None)
    return np.einsum("tnd,dc->tc", dmu, a[:d, cols]) + np.einsum("tnd,dc->tc", dlv, a[d:, cols])


@pytest.mark.parametrize("clip", [1e6, 0.05])
def test_one_inner_step_equals_a_hand_computed_gradient_step_on_phi(clip):
    m = linearised_model(2, 1, 3, 4, seed=1)
    b = batch64(2, 6, 2, 1, seed=2)
    phi0 = np.array([[0.1, -0.2, 0.3], [0.0, 0.5, -0.1]])
    g = hand_phi_gradient(m, b, phi0)
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    if clip < 1:
        assert (norm > clip).all(), "the clip must be active in this case"
    expected = phi0 - 0.01 * g * np.minimum(1.0, clip / norm)
    before = [p.detach().clone() for p in m.parameters()]
    phi1, loss0 = m.adapt(b, [0.01], clip, phi=torch.tensor(phi0))
    np.testing.assert_allclose(phi1.numpy(), expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(loss0.numpy(), m.nll(b, torch.tensor(phi0)).detach().numpy())
    # only phi changes, and each task's step uses its own data: task 1's step does not see task 0's batch
    assert all(torch.equal(p, q) and p.grad is None for p, q in zip(m.parameters(), before, strict=True))
    b_mixed = ModelBatch(*(torch.stack([x[0], x[0]]) for x in (b.obs, b.action, b.reward, b.next_obs)))
    phi_same, _ = m.adapt(b_mixed, [0.01], clip, phi=torch.tensor(phi0[[0, 0]]))
    np.testing.assert_allclose(phi_same[1].numpy(), expected[0], rtol=1e-9)


def test_clip_per_task_rescales_only_rows_above_the_norm():
    g = torch.tensor([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    np.testing.assert_allclose(clip_per_task(g, 1.0).numpy(), [[0.6, 0.8], [0.3, 0.4], [0.0, 0.0]], rtol=1e-6)
    # norms below 1 above a smaller bound are rescaled too (to 0.1 here), and rows below it are kept
    small = torch.tensor([[0.3, 0.4], [3e-3, 4e-3], [0.0, 0.05]], dtype=torch.float64)
    np.testing.assert_allclose(clip_per_task(small, 0.1).numpy(), [[0.06, 0.08], [3e-3, 4e-3], [0.0, 0.05]], rtol=1e-12)
    np.testing.assert_allclose(clip_per_task(small, 1e-3).numpy()[1], [6e-4, 8e-4], rtol=1e-12)


# --------------------------------------------------------------------------------------------- meta-gradient


@pytest.mark.parametrize("joint", [True, False])
def test_meta_gradient_is_second_order_and_matches_finite_differences(joint):
    torch.manual_seed(0)
    model = MierModel(2, 1, 2, (5, 5), joint=joint, generator=torch.Generator().manual_seed(3)).double()
    adapt, evaluate = batch64(2, 8, 2, 1, seed=4), batch64(2, 8, 2, 1, seed=5)
    lrs, clip = [0.5, 0.5], 1e6  # large steps make the second-order term large
    loss, _, _ = model.meta_loss(adapt, evaluate, lrs, clip, 0.01)
    params = dict(model.named_parameters())
    grads = torch.autograd.grad(loss, list(params.values()))
    grad = dict(zip(params, grads, strict=True))
    # the first-order approximation (phi_T treated as a constant) differs: the test can tell the two apart
    cm = model.context_model
    phi_t, _ = cm.adapt(adapt, lrs, clip)
    fo = torch.autograd.grad(cm.nll(evaluate, phi_t).mean(), cm.layers[0].weight)[0]
    assert not torch.allclose(fo, grad["context_model.layers.0.weight"], rtol=1e-2, atol=1e-6)
    rng = np.random.default_rng(0)
    eps = 1e-6
    for name in ("context_model.layers.0.weight", "context_model.layers.2.bias", "context_model.max_logvar"):
        p = params[name]
        for _ in range(3):
            idx = tuple(int(rng.integers(s)) for s in p.shape)
            with torch.no_grad():
                p[idx] += eps
                up = float(model.meta_loss(adapt, evaluate, lrs, clip, 0.01)[0])
                p[idx] -= 2 * eps
                down = float(model.meta_loss(adapt, evaluate, lrs, clip, 0.01)[0])
                p[idx] += eps
            fd = (up - down) / (2 * eps)
            assert float(grad[name][idx]) == pytest.approx(fd, rel=1e-5, abs=1e-8), (name, idx)


def test_learned_initial_context_gets_a_meta_gradient_and_fixed_one_does_not():
    b = batch64(2, 8, 2, 1, seed=6)
    fixed = MierModel(2, 1, 2, (5,), generator=torch.Generator().manual_seed(0)).double()
    learned = MierModel(2, 1, 2, (5,), learn_initial_context=True, generator=torch.Generator().manual_seed(0)).double()
    assert "context_model.phi0" not in dict(fixed.named_parameters())
    loss, _, _ = learned.meta_loss(b, b, [0.01, 0.01], 10.0, 0.01)
    loss.backward()
    assert learned.context_model.phi0.grad is not None and learned.context_model.phi0.grad.abs().sum() > 0
    np.testing.assert_array_equal(fixed.context_model.phi0.numpy(), 0.0)


def np_params(m: ContextModel) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    layers = [(lin.weight.detach().numpy(), lin.bias.detach().numpy()) for lin in m.layers]
    return layers, m.max_logvar.detach().numpy(), m.min_logvar.detach().numpy()


def np_forward(m: ContextModel, obs: np.ndarray, act: np.ndarray, phi: np.ndarray | None):
    """The model in NumPy: ``[s, a, phi]`` with phi tiled over the rows, leaky ReLU of slope 0.2, soft bounds."""
    layers, mx, mn = np_params(m)
    parts = [obs, act] + ([np.repeat(phi[:, None, :], obs.shape[1], 1)] if m.context_dim else [])
    x = np.concatenate(parts, -1)
    for w, b in layers[:-1]:
        z = x @ w.T + b
        x = np.where(z > 0, z, 0.2 * z)
    out = x @ layers[-1][0].T + layers[-1][1]
    d = m.out_dim
    return out[..., :d], np_soft_bound(out[..., d:], mx, mn)


def np_nll(m: ContextModel, b: ModelBatch, phi: np.ndarray | None) -> np.ndarray:
    """``[T]`` per-task loss: each head's mean over its dimensions and the (valid) rows, heads summed."""
    obs, act, rew, nxt = (x.numpy() for x in (b.obs, b.action, b.reward, b.next_obs))
    mu, lv = np_forward(m, obs, act, phi)
    y = np.concatenate(([rew[..., None]] if m.predict_reward else []) + ([nxt - obs] if m.predict_state else []), -1)
    per = (mu - y) ** 2 * np.exp(-lv) + lv
    w = np.ones(obs.shape[:2]) if b.mask is None else b.mask.numpy()
    total, start = np.zeros(obs.shape[0]), 0
    for size in m.heads:
        total += (per[..., start : start + size].mean(-1) * w).sum(1) / w.sum(1)
        start += size
    return total


def np_penalty(m: ContextModel, weight: float) -> float:
    _, mx, mn = np_params(m)
    return weight * (mx.sum() - mn.sum())


def np_step(m: ContextModel, b: ModelBatch, phi: np.ndarray, lr: float) -> np.ndarray:
    """One unclipped inner step with each task's gradient in phi by central finite differences of the NumPy loss."""
    grad, eps = np.zeros_like(phi), 1e-6
    for j in range(phi.shape[1]):
        up, down = phi.copy(), phi.copy()
        up[:, j] += eps
        down[:, j] -= eps
        grad[:, j] = (np_nll(m, b, up) - np_nll(m, b, down)) / (2 * eps)  # task t's loss depends on phi[t] only
    return phi - lr * grad


def scrambled(m: nn.Module, seed: int) -> nn.Module:
    """``m`` in float64 with random biases and log-variance bounds (zero biases and equal bounds hide mistakes)."""
    m = m.double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in m.named_parameters():
            if name.endswith("bias"):
                p.copy_(0.5 * torch.randn(p.shape, generator=g, dtype=p.dtype))
            elif name.endswith("max_logvar"):
                p.copy_(torch.rand(p.shape, generator=g, dtype=p.dtype))
            elif name.endswith("min_logvar"):
                p.copy_(-3.0 - torch.rand(p.shape, generator=g, dtype=p.dtype))
    return m


def test_context_model_forward_and_loss_match_numpy_and_refuse_bad_use():
    m = scrambled(ContextModel(2, 1, 3, (6, 4), generator=torch.Generator().manual_seed(0)), seed=1)
    b = batch64(2, 7, 2, 1, seed=3)
    phi = np.array([[0.3, -1.0, 0.5], [-0.2, 0.8, 1.5]])
    mu, lv = np_forward(m, b.obs.numpy(), b.action.numpy(), phi)
    got_mu, got_lv = m(b.obs, b.action, torch.tensor(phi))
    with torch.no_grad():
        pre = m.layers[0](torch.cat([b.obs, b.action, torch.tensor(phi)[:, None].expand(2, 7, 3)], -1))
    assert (pre < 0).any() and (pre > 0).any(), "both parts of the leaky ReLU are used"
    np.testing.assert_allclose(got_mu.detach().numpy(), mu, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got_lv.detach().numpy(), lv, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(m.nll(b, torch.tensor(phi)).detach().numpy(), np_nll(m, b, phi), rtol=1e-10)
    # a fixed phi0 by default: a zero buffer, not a parameter
    assert "phi0" in dict(m.named_buffers()) and "phi0" not in dict(m.named_parameters())
    with pytest.raises(ValueError, match="^a ContextModel predicts the reward, the state change or both$"):
        ContextModel(2, 1, 3, (4,), predict_reward=False, predict_state=False)
    with pytest.raises(ValueError, match="^this model takes a context phi$"):
        m(b.obs, b.action)


def test_gaussian_nll_splits_any_number_of_heads():
    rng = np.random.default_rng(4)
    mean, lv, y = (rng.normal(size=(2, 4, 6)) for _ in range(3))
    per = (mean - y) ** 2 * np.exp(-lv) + lv
    expected = per[..., 0:2].mean((1, 2)) + per[..., 2:3].mean((1, 2)) + per[..., 3:6].mean((1, 2))
    got = gaussian_nll(*(torch.tensor(x) for x in (mean, lv, y)), (2, 1, 3))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


@pytest.mark.parametrize("joint", [True, False])
def test_mier_model_loss_meta_loss_and_adapt_match_numpy(joint):
    """The model's NLL (both models' in the separate mode), the meta-loss with its bound penalties and diagnostics
    after one inner step computed in NumPy, and ``adapt`` from a given phi (none or one step)."""
    model = scrambled(MierModel(2, 1, 2, (5,), joint=joint, generator=torch.Generator().manual_seed(2)), seed=5)
    assert model.joint is joint and model.context_dim == 2
    cm, sm = model.context_model, model.state_model
    assert (sm is None) is joint and cm.heads == ((1, 2) if joint else (1,))
    adapt, evaluate = batch64(2, 6, 2, 1, seed=6), batch64(2, 6, 2, 1, seed=7)
    phi = np.array([[0.4, -0.3], [1.0, 0.2]])
    state = np.zeros(2) if sm is None else np_nll(sm, evaluate, None)
    np.testing.assert_allclose(
        model.nll(evaluate, torch.tensor(phi)).detach().numpy(), np_nll(cm, evaluate, phi) + state, rtol=1e-10
    )
    # no step: the given phi (not phi0) comes back, and its loss is the loss before any step
    same, loss0 = cm.adapt(adapt, [], 1e6, torch.tensor(phi))
    np.testing.assert_allclose(same.numpy(), phi)
    np.testing.assert_allclose(loss0.numpy(), np_nll(cm, adapt, phi), rtol=1e-10)
    np.testing.assert_allclose(model.adapt(adapt, [], 1e6, torch.tensor(phi)).numpy(), phi)
    np.testing.assert_allclose(
        model.adapt(adapt, [0.3], 1e6, torch.tensor(phi)).numpy(), np_step(cm, adapt, phi, 0.3), rtol=1e-6
    )
    # the meta-loss: one inner step from phi0 = 0 on `adapt`, the NLL on `evaluate`, the bound penalties
    phi1 = np_step(cm, adapt, np.zeros((2, 2)), 0.3)
    loss, phi_t, info = model.meta_loss(adapt, evaluate, [0.3], 1e6, 0.25)
    np.testing.assert_allclose(phi_t.numpy(), phi1, rtol=1e-6)
    post = np_nll(cm, evaluate, phi1).mean()
    expected = post + np_penalty(cm, 0.25)
    keys = {"train/model_loss_pre_adapt", "train/model_loss_post_adapt"}
    if sm is not None:
        expected += np_nll(sm, evaluate, None).mean() + np_penalty(sm, 0.25)
        keys.add("train/state_model_loss")
        assert float(info["train/state_model_loss"]) == pytest.approx(np_nll(sm, evaluate, None).mean(), rel=1e-9)
    assert set(info) == keys
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-7)
    assert float(info["train/model_loss_pre_adapt"]) == pytest.approx(np_nll(cm, adapt, np.zeros((2, 2))).mean())
    assert float(info["train/model_loss_post_adapt"]) == pytest.approx(post, rel=1e-7)


# --------------------------------------------------------------------------------------------- SAC


def test_twin_q_target_with_entropy_term_matches_numpy():
    rng = np.random.default_rng(1)
    r, d = rng.normal(size=6), (rng.random(6) < 0.3).astype(float)
    q, lp = rng.normal(size=(2, 6)), rng.normal(size=6)
    expected = 2.0 * r + (1 - d) * 0.9 * (np.minimum(q[0], q[1]) - 0.3 * lp)
    got = twin_q_target(*(torch.tensor(x) for x in (r, d, q, lp)), 0.3, 0.9, reward_scale=2.0)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def _sac_nets(g: torch.Generator, obs_dim: int, act_dim: int, c: int):
    """A small policy on (s, phi) and twin Q / target twin Q on (s, phi, a), drawn from ``g``."""
    policy = TanhGaussianPolicy(obs_dim + c, act_dim, [8], g)
    qf, tq = EnsembleMLP(2, obs_dim + c + act_dim, 1, [8], g), EnsembleMLP(2, obs_dim + c + act_dim, 1, [8], g)
    return policy, qf, tq


def test_sac_losses_match_numpy_on_real_networks():
    g = torch.Generator().manual_seed(0)
    obs_dim, act_dim, c, n = 3, 2, 2, 7
    policy, qf, tq = _sac_nets(g, obs_dim, act_dim, c)

    def r(*s):
        return torch.randn(*s, generator=g)

    fb = FlatBatch(r(n, obs_dim), r(n, act_dim).tanh(), r(n), r(n, obs_dim), (r(n) > 0.5).float(), r(n, c))
    alpha = torch.tensor(0.2)
    gen_a, gen_b = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    loss, info = twin_q_loss(qf, tq, policy, fb, alpha, 0.99, 1.0, gen_a)
    with torch.no_grad():
        nxt = policy(torch.cat([fb.next_obs, fb.z], -1), generator=gen_b)
        qn = tq(torch.cat([fb.next_obs, fb.z, nxt.action], -1)).squeeze(-1).numpy()
        q = qf(torch.cat([fb.obs, fb.z, fb.action], -1)).squeeze(-1).numpy()
    y = fb.reward.numpy() + (1 - fb.terminated.numpy()) * 0.99 * (qn.min(0) - 0.2 * nxt.log_prob.numpy())
    assert float(loss.detach()) == pytest.approx(sum(0.5 * np.mean((q[i] - y) ** 2) for i in range(2)), rel=1e-5)
    out = policy(torch.cat([fb.obs, fb.z], -1), generator=gen_a)
    pl, _ = policy_loss(out, qf, fb.obs, fb.z, alpha)
    with torch.no_grad():
        qa = qf(torch.cat([fb.obs, fb.z, out.action], -1)).squeeze(-1).numpy()
    lp = out.log_prob.detach().numpy()
    assert float(pl.detach()) == pytest.approx(np.mean(0.2 * lp - qa.min(0)), rel=1e-5)
    pl.backward()
    assert all(p.grad is None for p in qf.parameters()), "the policy loss must not train Q"
    log_alpha = torch.tensor(-0.4, requires_grad=True)
    al, _ = temperature_loss(log_alpha, out.log_prob, -1.0)
    assert float(al.detach()) == pytest.approx(-np.mean(-0.4 * (lp - 1.0)), rel=1e-6)
    al.backward()
    assert float(log_alpha.grad) == pytest.approx(-np.mean(lp - 1.0), rel=1e-5)


def test_sac_losses_weigh_rows_scale_rewards_and_report_their_parts():
    """Weighted rows and a reward scale in the critic loss, the default scale 1 of the target, and every
    diagnostic against numpy."""
    rng = np.random.default_rng(2)
    r, d = rng.normal(size=5), (rng.random(5) < 0.4).astype(float)
    q2, lp2 = rng.normal(size=(2, 5)), rng.normal(size=5)
    got = twin_q_target(*(torch.tensor(x) for x in (r, d, q2, lp2)), 0.1, 0.8)  # reward_scale left at 1
    np.testing.assert_allclose(got.numpy(), r + (1 - d) * 0.8 * (q2.min(0) - 0.1 * lp2), rtol=1e-12)

    g = torch.Generator().manual_seed(3)
    obs_dim, act_dim, c, n = 2, 2, 1, 6
    policy, qf, tq = _sac_nets(g, obs_dim, act_dim, c)

    def rn(*s):
        return torch.randn(*s, generator=g)

    w = torch.tensor([0.0, 0.5, 1.0, 2.0, 3.0, 0.25])
    fb = FlatBatch(rn(n, obs_dim), rn(n, act_dim).tanh(), rn(n), rn(n, obs_dim), torch.zeros(n), rn(n, c), weight=w)
    alpha = torch.tensor(0.3)
    loss, info = twin_q_loss(qf, tq, policy, fb, alpha, 0.9, 5.0, torch.Generator().manual_seed(8))
    with torch.no_grad():
        nxt = policy(torch.cat([fb.next_obs, fb.z], -1), generator=torch.Generator().manual_seed(8))
        qn = tq(torch.cat([fb.next_obs, fb.z, nxt.action], -1)).squeeze(-1).numpy()
        q = qf(torch.cat([fb.obs, fb.z, fb.action], -1)).squeeze(-1).numpy()
    y = 5.0 * fb.reward.numpy() + 0.9 * (qn.min(0) - 0.3 * nxt.log_prob.numpy())
    expect = sum(np.mean(w.numpy() * 0.5 * (q[i] - y) ** 2) for i in range(2))
    assert float(loss.detach()) == pytest.approx(expect, rel=1e-5)
    assert float(info["train/qf_loss"]) == pytest.approx(expect, rel=1e-5)
    assert float(info["train/q_mean"]) == pytest.approx(q.mean(), rel=1e-5)
    assert float(info["train/q_target"]) == pytest.approx(y.mean(), rel=1e-5)

    out = policy(torch.cat([fb.obs, fb.z], -1), generator=g)
    pl, pinfo = policy_loss(out, qf, fb.obs, fb.z, alpha)
    lp = out.log_prob.detach().numpy()
    with torch.no_grad():
        qa = qf(torch.cat([fb.obs, fb.z, out.action], -1)).squeeze(-1).numpy()
    assert float(pinfo["train/policy_loss"]) == pytest.approx(np.mean(0.3 * lp - qa.min(0)), rel=1e-5)
    assert float(pinfo["train/log_pi"]) == pytest.approx(lp.mean(), rel=1e-5)
    log_alpha = torch.tensor(0.2, requires_grad=True)
    al, ainfo = temperature_loss(log_alpha, out.log_prob, -2.0)
    assert float(ainfo["train/alpha_loss"]) == pytest.approx(-np.mean(0.2 * (lp - 2.0)), rel=1e-5)
    assert float(ainfo["train/alpha"]) == pytest.approx(np.exp(0.2), rel=1e-6)


# --------------------------------------------------------------------------------------------- relabeling


def relabel_setup(joint: bool):
    model = MierModel(3, 2, 2, (8,), joint=joint, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    t, n = 2, 5

    def r(*s):
        return torch.randn(*s, generator=g)

    batch = TorchTransitions(r(t, n, 3), r(t, n, 2).tanh(), r(t, n), r(t, n, 3), torch.zeros(t, n),
                             torch.zeros(t, n), r(t, n), r(t, n, 2))  # fmt: skip
    return model, batch, r(t, 2)


@pytest.mark.parametrize("joint", [True, False])
def test_model_relabel_rewards_and_next_states_are_the_adapted_models_mean(joint):
    model, batch, phi = relabel_setup(joint)
    calls = []

    def act(o: torch.Tensor, z: torch.Tensor) -> Action:
        calls.append(z)
        a = torch.tanh(o[:, :2] + z)
        return Action(a, torch.zeros(o.shape[0]), o[:, :2] + z)

    def term(task, o, a, o2):
        return o2[..., 0] > task[0]

    out = model_relabel(model, phi, batch, np.array([0.1]), "model", act, term, sample=False)
    expected_a = torch.tanh(batch.obs[..., :2] + phi[:, None, :])
    torch.testing.assert_close(out.action, expected_a)
    with torch.no_grad():
        mean, _ = model.context_model(batch.obs, expected_a, phi)
        delta = mean[..., 1:] if joint else model.state_model(batch.obs, expected_a, None)[0]
    torch.testing.assert_close(out.reward, mean[..., 0])
    torch.testing.assert_close(out.next_obs, batch.obs + delta)
    np.testing.assert_array_equal(out.terminated.numpy(), (out.next_obs[..., 0] > 0.1).float().numpy())
    torch.testing.assert_close(calls[0], phi[:, None, :].expand(2, 5, 2).reshape(10, 2))  # phi_T of each slot


def test_off_policy_relabel_keeps_stored_actions_and_next_states_and_samples_the_reward():
    model, batch, phi = relabel_setup(joint=True)
    batch = TorchTransitions(**{**batch.__dict__, "terminated": (batch.reward > 0).float()})
    out = model_relabel(model, phi, batch, np.array([0.0]), "off_policy", None, None,  # type: ignore[arg-type]
                        torch.Generator().manual_seed(5))  # fmt: skip
    for name in ("obs", "action", "next_obs", "terminated", "pre_tanh", "log_prob"):
        torch.testing.assert_close(getattr(out, name), getattr(batch, name))
    with torch.no_grad():
        mean, lv = model.context_model(batch.obs, batch.action, phi)
    eps = torch.randn(mean.shape, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(out.reward, (mean + torch.exp(0.5 * lv) * eps)[..., 0])
    assert not torch.allclose(out.reward, mean[..., 0])


def test_model_relabel_passes_sample_and_generator_to_the_model_and_every_array_to_the_termination():
    """A recording stand-in for the model: ``sample`` and the generator reach ``predict`` unchanged (both modes),
    the termination function gets the task, the stored states, the policy's actions and the model's next states,
    and ``terminated`` comes back as float32; an unknown mode is refused by name."""
    _, batch, phi = relabel_setup(joint=True)
    seen: list[tuple] = []

    class Recorder:
        def predict(self, obs, action, phi, sample=True, generator=None):
            seen.append((obs, action, phi, sample, generator))
            return obs[..., 0] * 2.0, obs + 1.0

    def act(o: torch.Tensor, z: torch.Tensor) -> Action:
        return Action(torch.tanh(o[:, :2]), torch.full((o.shape[0],), -0.5), o[:, :2])

    args: list[tuple] = []

    def term(task, o, a, o2):
        args.append((task, o, a, o2))
        return o2[..., 1] > 1.0

    gen, task = torch.Generator(), np.array([0.3])
    for sample in (True, False):
        seen.clear(), args.clear()
        out = model_relabel(Recorder(), phi, batch, task, "model", act, term, gen, sample=sample)
        ((obs, action, got_phi, got_sample, got_gen),) = seen
        assert got_sample is sample and got_gen is gen and got_phi is phi and obs is batch.obs
        torch.testing.assert_close(action, torch.tanh(batch.obs[..., :2]))
        ((t_task, o, a, o2),) = args
        assert t_task is task
        np.testing.assert_array_equal(o, batch.obs.numpy())
        np.testing.assert_array_equal(a, torch.tanh(batch.obs[..., :2]).numpy())
        np.testing.assert_array_equal(o2, (batch.obs + 1.0).numpy())
        assert out.terminated.dtype == torch.float32
        torch.testing.assert_close(out.terminated, (batch.obs[..., 1] + 1.0 > 1.0).float())
        torch.testing.assert_close(out.log_prob, torch.full((2, 5), -0.5))
        seen.clear()
        model_relabel(Recorder(), phi, batch, task, "off_policy", act, term, gen, sample=sample)
        assert seen[0][3] is sample and seen[0][4] is gen
    with pytest.raises(ValueError, match="unknown relabel mode 'dyna'; allowed: model, off_policy"):
        model_relabel(Recorder(), phi, batch, task, "dyna", act, term)  # type: ignore[arg-type]


@pytest.mark.parametrize("joint", [True, False])
def test_predict_samples_by_default_from_the_callers_generator_in_the_models_dtype(joint):
    """By default ``predict`` draws ``mean + exp(logvar / 2) * eps`` with float64 noise for a float64 model, from the
    caller's generator only (the context model's noise first, then the state model's); ``sample=False`` gives the
    mean. (Float32 noise differs from float64 noise of the same seed in value, not just in rounding.)"""
    model = MierModel(3, 2, 2, (8,), joint=joint, generator=torch.Generator().manual_seed(0)).double()
    g = torch.Generator().manual_seed(1)
    obs, act, phi = (torch.randn(*s, generator=g, dtype=torch.float64) for s in ((2, 8, 3), (2, 8, 2), (2, 2)))
    with torch.no_grad():
        mean, lv = model.context_model(obs, act, phi)
        if not joint:
            s_mean, s_lv = model.state_model(obs, act, None)
    noise = torch.Generator().manual_seed(5)
    out = mean + torch.exp(0.5 * lv) * torch.randn(mean.shape, generator=noise, dtype=torch.float64)
    if joint:
        want_r, want_s = out[..., 0], obs + out[..., 1:]
    else:
        eps = torch.randn(s_mean.shape, generator=noise, dtype=torch.float64)
        want_r, want_s = out[..., 0], obs + s_mean + torch.exp(0.5 * s_lv) * eps
    torch.manual_seed(0)
    state = torch.get_rng_state()
    r, s = model.predict(obs, act, phi, generator=torch.Generator().manual_seed(5))
    assert torch.equal(torch.get_rng_state(), state)
    assert r.dtype == s.dtype == torch.float64 and r.shape == (2, 8) and s.shape == (2, 8, 3)
    torch.testing.assert_close(r, want_r, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(s, want_s, rtol=1e-12, atol=0.0)
    r2, s2 = model.predict(obs, act, phi, generator=torch.Generator().manual_seed(6))
    assert not torch.allclose(r2, r) and not torch.allclose(s2, s)
    r0, s0 = model.predict(obs, act, phi, sample=False, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(r0, mean[..., 0])
    torch.testing.assert_close(s0, obs + (mean[..., 1:] if joint else s_mean))


@pytest.mark.parametrize("joint", [True, False])
def test_predict_draws_its_noise_on_the_models_device(joint):
    """On torch's data-less meta device (a stand-in for an accelerator) the sampled outputs stay there, with the
    caller's (CPU) generator or without one."""
    model = MierModel(3, 2, 2, (8,), joint=joint, generator=torch.Generator().manual_seed(0)).to("meta")
    obs, act, phi = (torch.zeros(*s, device="meta") for s in ((2, 5, 3), (2, 5, 2), (2, 2)))
    for gen in (None, torch.Generator().manual_seed(1)):
        r, s = model.predict(obs, act, phi, generator=gen)
        assert r.device.type == s.device.type == "meta" and r.shape == (2, 5) and s.shape == (2, 5, 3)


# --------------------------------------------------------------------------------------------- agent


def tiny_agent(**kw) -> MierAgent:
    cfg = MierConfig(context_dim=2, model_hidden=(8,), net_size=8, n_layers=1, **kw)
    return MierAgent(3, 2, cfg, torch.device("cpu"), torch.Generator().manual_seed(0))


def test_agent_update_routes_no_rl_gradient_into_the_model_and_infer_is_the_inner_loop():
    from metarelabel.data.types import TorchMetaBatch

    agent = tiny_agent()
    _, batch, _ = relabel_setup(joint=True)
    mb = TorchMetaBatch(torch.arange(2), torch.zeros(2, 1), torch.zeros(2, dtype=torch.bool), batch, batch)
    model_before = [p.detach().clone() for p in agent.model.parameters()]
    sac_before = [p.detach().clone() for p in agent.policy.parameters()]
    agent.sac_update(batch, torch.ones(2, 2))
    assert all(torch.equal(p, q) for p, q in zip(agent.model.parameters(), model_before, strict=True))
    assert not all(torch.equal(p, q) for p, q in zip(agent.policy.parameters(), sac_before, strict=True))
    info = agent.update(mb)
    assert {"train/model_loss", "train/qf_loss", "train/alpha", "train/model_loss_post_adapt"} <= set(info)
    with torch.no_grad():
        phi = agent.infer(batch).sample()
    expected = agent.model.adapt(ModelBatch(batch.obs, batch.action, batch.reward, batch.next_obs), [0.01, 0.01], 10.0)
    torch.testing.assert_close(phi, expected)
    torch.testing.assert_close(agent.prior(3).sample(), torch.zeros(3, 2))
    # the online belief re-adapts on all context so far, padded steps masked out
    belief = agent.online_belief(2)
    belief.observe(batch, torch.ones(2, 5))
    pad = TorchTransitions(**{k: v * 100 for k, v in batch.__dict__.items() if v is not None})
    belief.observe(pad, torch.zeros(2, 5))
    torch.testing.assert_close(belief.current().sample(), expected)


def test_mier_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="fast_adapt_lr"):
        MierConfig(fast_adapt_lr=0.0).check()
    with pytest.raises(ConfigError, match="model_hidden"):
        MierConfig(model_hidden=()).check()


def test_mier_config_names_each_bad_setting_and_accepts_the_edges():
    MierConfig().check()
    MierConfig(fast_adapt_steps=0, logvar_bound_weight=0.0, discount=0.0, soft_target_tau=1.0).check()
    MierConfig(discount=1.0, model_hidden=(1,), init="fan_in").check()
    for name in ("context_dim", "fast_adapt_lr", "inner_grad_clip", "model_lr", "outer_grad_clip", "net_size",
                 "n_layers", "policy_lr", "qf_lr", "alpha_lr", "rl_reward_scale"):  # fmt: skip
        with pytest.raises(ConfigError, match=rf"^{name}: must be > 0, got 0$"):
            MierConfig(**{name: 0}).check()
    for name in ("fast_adapt_steps", "logvar_bound_weight"):
        with pytest.raises(ConfigError, match=rf"^{name}: must be >= 0, got -1$"):
            MierConfig(**{name: -1}).check()
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match=rf"^discount: must be in \[0, 1\], got {bad}$"):
            MierConfig(discount=bad).check()
    with pytest.raises(ConfigError, match="^model_hidden: needs at least one hidden layer$"):
        MierConfig(model_hidden=()).check()
    with pytest.raises(ConfigError, match=r"^model_hidden\[1\]: must be > 0, got 0$"):
        MierConfig(model_hidden=(4, 0)).check()
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match=rf"^soft_target_tau: must be in \(0, 1\], got {bad}$"):
            MierConfig(soft_target_tau=bad).check()
    with pytest.raises(ConfigError, match="^init: must be 'rlkit' or 'fan_in', got 'xavier'$"):
        MierConfig(init="xavier").check()  # type: ignore[arg-type]


AGENT_LRS = {"model_lr": 2e-3, "qf_lr": 5e-3, "policy_lr": 7e-4, "alpha_lr": 4e-2}


def adam_first_step(p0: torch.Tensor, grad: torch.Tensor, lr: float) -> torch.Tensor:
    """Adam's first step in closed form: the bias-corrected moments are ``g`` and ``g^2``."""
    return p0 - lr * grad / (grad.abs() + 1e-8)


@pytest.mark.parametrize("joint", [True, False])
def test_agent_builds_its_networks_from_the_config_and_the_generator(joint):
    cfg = MierConfig(context_dim=2, model_hidden=(6, 5), joint_model=joint, learn_initial_context=not joint,
                     net_size=4, n_layers=2, init="fan_in", **AGENT_LRS)  # fmt: skip
    torch.manual_seed(123)
    agent = MierAgent(3, 2, cfg, torch.device("cpu"), torch.Generator().manual_seed(9))
    torch.manual_seed(456)  # the global RNG plays no part
    g = torch.Generator().manual_seed(9)
    model = MierModel(3, 2, 2, (6, 5), joint=joint, learn_initial_context=not joint, generator=g)
    policy = TanhGaussianPolicy(5, 2, [4, 4], g, init="fan_in")
    qf = EnsembleMLP(2, 7, 1, [4, 4], g, init="fan_in")
    for mine, ref in ((agent.model, model), (agent.policy, policy), (agent.qf, qf), (agent.target_qf, qf)):
        a, b = mine.state_dict(), ref.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (agent.model.state_model is None) is joint
    assert ("context_model.phi0" in dict(agent.model.named_parameters())) is (not joint)
    assert (agent.obs_dim, agent.action_dim, agent.latent_dim, agent.device) == (3, 2, 2, torch.device("cpu"))
    # the target is a copy with its own frozen tensors; log alpha starts at 0 (alpha = 1)
    assert all(not p.requires_grad for p in agent.target_qf.parameters())
    assert all(p.requires_grad for p in agent.qf.parameters())
    assert not {id(p) for p in agent.target_qf.parameters()} & {id(p) for p in agent.qf.parameters()}
    assert agent.log_alpha.shape == () and float(agent.log_alpha.detach()) == 0.0 and agent.log_alpha.requires_grad
    # the optimizers: the model's parameters at model_lr; the critics, the policy and log alpha at their own rates
    (mg,) = agent.model_optim.param_groups
    assert mg["lr"] == 2e-3 and [id(p) for p in mg["params"]] == [id(p) for p in agent.model.parameters()]
    groups = agent.sac_optim.param_groups
    assert [gr["lr"] for gr in groups] == [5e-3, 7e-4, 4e-2]
    for gr, mod in zip(
        groups, ([*agent.qf.parameters()], [*agent.policy.parameters()], [agent.log_alpha]), strict=True
    ):
        assert [id(p) for p in gr["params"]] == [id(p) for p in mod]


def agent_and_batch(**kw):
    agent = tiny_agent(**{**AGENT_LRS, **kw})
    with torch.no_grad():  # a target that differs from the critic
        for p in agent.target_qf.parameters():
            p.add_(0.05)
    _, batch, _ = relabel_setup(joint=True)
    g = torch.Generator().manual_seed(11)
    other = TorchTransitions(**{k: v + 0.3 * torch.randn(v.shape, generator=g) for k, v in batch.__dict__.items()
                                if v is not None})  # fmt: skip
    return agent, batch, other


def test_sac_update_steps_each_network_on_its_own_loss_with_its_learning_rate():
    """Every gradient after the SAC step is the gradient of its own loss (critics: the critic loss; policy: the
    actor loss; log alpha: the temperature loss), drawn with the given generator, and every parameter took Adam's
    first step at its group's rate."""
    agent, batch, _ = agent_and_batch(rl_reward_scale=2.0, discount=0.8, target_entropy=-0.5)
    ref = copy.deepcopy(agent)
    phi = torch.randn(2, 2, generator=torch.Generator().manual_seed(5))
    fb = flatten(batch, phi)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # the critics' target by hand, next actions drawn first
        nxt = ref.policy(torch.cat([fb.next_obs, fb.z], -1), generator=g)
        qn = ref.target_qf(torch.cat([fb.next_obs, fb.z, nxt.action], -1)).squeeze(-1)
        y = 2.0 * fb.reward + (1 - fb.terminated) * 0.8 * (qn.min(0).values - nxt.log_prob)  # alpha = 1
    q = ref.qf(torch.cat([fb.obs, fb.z, fb.action], -1)).squeeze(-1)
    q_grads = torch.autograd.grad((0.5 * (q - y).pow(2).mean(-1)).sum(), list(ref.qf.parameters()))
    out = ref.policy(torch.cat([fb.obs, fb.z], -1), generator=g)
    qa = ref.qf(torch.cat([fb.obs, fb.z, out.action], -1)).squeeze(-1).min(0).values
    pi_grads = torch.autograd.grad((out.log_prob - qa).mean(), list(ref.policy.parameters()))
    a_grad = -(out.log_prob.detach() - 0.5).mean()  # d/d log_alpha of -mean(log_alpha (log_pi + target_entropy))
    torch.manual_seed(77)  # the global RNG plays no part
    info = agent.sac_update(batch, phi, generator=torch.Generator().manual_seed(3))
    assert float(info["train/log_pi"]) == pytest.approx(float(out.log_prob.detach().mean()), rel=1e-5)
    for mod, grads, lr in ((agent.qf, q_grads, 5e-3), (agent.policy, pi_grads, 7e-4)):
        before = ref.qf if mod is agent.qf else ref.policy
        for p, p0, gr in zip(mod.parameters(), before.parameters(), grads, strict=True):
            torch.testing.assert_close(p.grad, gr, rtol=1e-4, atol=1e-7)
            torch.testing.assert_close(p.detach(), adam_first_step(p0.detach(), gr, lr), rtol=1e-5, atol=1e-7)
    assert float(agent.log_alpha.grad) == pytest.approx(float(a_grad), rel=1e-5)
    assert float(agent.log_alpha.detach()) == pytest.approx(
        float(adam_first_step(torch.tensor(0.0), a_grad, 4e-2)), rel=1e-5
    )


def reference_clip(named: dict[str, torch.Tensor], heads: tuple[int, ...], c: float) -> dict[str, torch.Tensor]:
    """The reference's outer clip, written out: the trunk (every ``context_model.layers`` tensor) as one flat vector
    to norm ``c``; each head's slice of each log-variance bound on its own; the state model unclipped."""
    trunk = [k for k in named if k.startswith("context_model.layers.")]
    total = float(torch.cat([named[k].flatten() for k in trunk]).norm())
    out = {k: named[k] * min(1.0, c / total) for k in trunk}
    for k in ("context_model.max_logvar", "context_model.min_logvar"):
        parts, start = [], 0
        for size in heads:
            part = named[k][start : start + size]
            parts.append(part * min(1.0, c / float(part.norm())))
            start += size
        out[k] = torch.cat(parts)
    out.update({k: v for k, v in named.items() if k.startswith("state_model.")})
    return out


@pytest.mark.parametrize(("joint", "c", "w"), [(True, 2.0, 1.5), (False, 1.0, 0.75)])
def test_model_update_clips_the_trunks_meta_gradient_globally_and_update_reports_phi_norm(joint, c, w):
    """The outer clip ``c`` and the bound weight ``w`` are chosen so that each grouping rule shows."""
    agent, context, rl = agent_and_batch(fast_adapt_lr=0.05, fast_adapt_steps=3, inner_grad_clip=0.5,
                                         outer_grad_clip=c, logvar_bound_weight=w, joint_model=joint)  # fmt: skip
    ref = copy.deepcopy(agent)
    lrs = [0.05] * 3
    adapt_b = ModelBatch(context.obs, context.action, context.reward, context.next_obs)
    eval_b = ModelBatch(rl.obs, rl.action, rl.reward, rl.next_obs)
    loss, phi_t, _ = ref.model.meta_loss(adapt_b, eval_b, lrs, 0.5, w)
    names = [k for k, _ in ref.model.named_parameters()]
    raw = dict(zip(names, torch.autograd.grad(loss, list(ref.model.parameters())), strict=True))
    trunk_norms = [float(v.norm()) for k, v in raw.items() if k.startswith("context_model.layers.")]
    trunk_total = float(np.linalg.norm(trunk_norms))
    # the global clip, not a per-tensor one: the trunk is clipped as a whole, yet one of its tensors is below the
    # norm on its own (a per-tensor clip would leave it alone)
    assert trunk_total > c > min(trunk_norms), (trunk_total, trunk_norms)
    cm = ref.model.context_model
    if joint:  # per head: the whole bound is above the norm, its reward slice below (kept), its state slice above
        lo = raw["context_model.min_logvar"]
        assert float(lo.norm()) > c > float(lo[:1].norm()) and float(lo[1:].norm()) > c
    else:
        assert float(raw["context_model.min_logvar"].norm()) < c, "a bound below the norm keeps its gradient"
        state_norm = float(torch.cat([v.flatten() for k, v in raw.items() if k.startswith("state_model.")]).norm())
        assert state_norm > c, "the state model's gradient would be clipped if it were"
    expected = reference_clip(raw, cm.heads, c)
    clipped = [expected[k] for k in names]
    mb = TorchMetaBatch(torch.arange(2), torch.zeros(2, 1), torch.zeros(2, dtype=torch.bool), rl=rl, context=context)
    info = agent.update(mb, generator=torch.Generator().manual_seed(4))
    assert float(info["train/model_loss"]) == pytest.approx(float(loss.detach()), rel=1e-6)
    assert "phi_t" not in info
    assert float(info["train/phi_norm"]) == pytest.approx(float(phi_t.norm(dim=-1).mean()), rel=1e-6)
    params = zip(agent.model.parameters(), ref.model.parameters(), clipped, strict=True)
    for p, p0, gr in params:
        torch.testing.assert_close(p.grad, gr, rtol=1e-4, atol=1e-9)
        torch.testing.assert_close(p.detach(), adam_first_step(p0.detach(), gr, 2e-3), rtol=1e-5, atol=1e-7)
    # the SAC step of `update` draws from the given generator: a second agent with another global RNG agrees
    twin = copy.deepcopy(ref)
    torch.manual_seed(1)
    twin.update(mb, generator=torch.Generator().manual_seed(4))
    torch.manual_seed(2)
    again = copy.deepcopy(ref)
    again.update(mb, generator=torch.Generator().manual_seed(4))
    for a, b in zip(twin.policy.parameters(), again.policy.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # the SAC step read phi_T: the critics' parameters after the step match those of sac_update on ref's phi_T
    ref.model_update(context, rl)
    ref.sac_update(rl, phi_t, torch.Generator().manual_seed(4))
    for a, b in zip(agent.qf.parameters(), ref.qf.parameters(), strict=True):
        torch.testing.assert_close(a, b)


def test_infer_masks_padded_rows_and_online_belief_starts_at_the_prior():
    agent = tiny_agent(fast_adapt_lr=0.2, fast_adapt_steps=3, inner_grad_clip=0.3)
    _, batch, _ = relabel_setup(joint=True)
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0, 1.0]])
    keep = torch.tensor([[0, 1, 2], [2, 3, 4]])

    def rows(x):
        return torch.stack([x[t, keep[t]] for t in range(2)])

    valid = ModelBatch(rows(batch.obs), rows(batch.action), rows(batch.reward), rows(batch.next_obs))
    phi = agent.infer(batch, mask).sample()
    torch.testing.assert_close(phi, agent.model.adapt(valid, [0.2] * 3, 0.3))
    assert not torch.allclose(phi, agent.infer(batch).sample())
    belief = agent.online_belief(3)
    torch.testing.assert_close(belief.current().sample(), torch.zeros(3, 2))
    belief.observe(batch, mask.bool())
    torch.testing.assert_close(belief.current().sample(), phi)


def test_log_prob_is_the_density_of_the_acted_action_for_batched_inputs():
    agent = tiny_agent()
    g = torch.Generator().manual_seed(2)
    obs, z = torch.randn(4, 3, 3, generator=g), torch.randn(4, 3, 2, generator=g)
    act = agent.act(obs.reshape(12, 3), z.reshape(12, 2), generator=g)
    lp = agent.log_prob(obs, z, act.pre_tanh.reshape(4, 3, 2))
    torch.testing.assert_close(lp, act.log_prob.reshape(4, 3))


def test_act_deterministic_is_the_tanh_of_the_policy_mean_with_log_prob_zero_and_keeps_leading_axes():
    """``deterministic=True``: ``pre_tanh`` is the policy's mean for ``[s, z]``, whatever the generator, and the
    log-prob is 0; sampled actions of ``[T, N, ...]`` inputs are those of their ``[T * N, ...]`` rows and differ
    from the mean."""
    agent = tiny_agent()
    g = torch.Generator().manual_seed(2)
    obs, z = torch.randn(4, 3, 3, generator=g), torch.randn(4, 3, 2, generator=g)
    with torch.no_grad():
        mean, _ = agent.policy.distribution(torch.cat([obs, z], -1))
    a = agent.act(obs, z, deterministic=True, generator=torch.Generator().manual_seed(3))
    b = agent.act(obs, z, deterministic=True, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a.pre_tanh, mean)
    torch.testing.assert_close(a.action, torch.tanh(mean))
    torch.testing.assert_close(b.action, a.action)
    torch.testing.assert_close(a.log_prob, torch.zeros(4, 3))
    sampled = agent.act(obs, z, generator=torch.Generator().manual_seed(3))
    flat = agent.act(obs.reshape(12, 3), z.reshape(12, 2), generator=torch.Generator().manual_seed(3))
    assert sampled.action.shape == (4, 3, 2) and sampled.log_prob.shape == (4, 3)
    torch.testing.assert_close(sampled.action.reshape(12, 2), flat.action)
    torch.testing.assert_close(sampled.log_prob.reshape(12), flat.log_prob)
    assert not torch.allclose(sampled.pre_tanh, mean)


# --------------------------------------------------------------------------------------------- learning


def known_dynamics(c: torch.Tensor, n: int, g: torch.Generator) -> ModelBatch:
    """A tiny family with known dynamics: task ``c`` in [-1, 1] drifts the state, ``s' = s + 0.1 a + 0.2 c``, and
    sets the reward slope, ``r = c s_0 - 0.1 |a|^2``; states and actions uniform in [-1, 1]^2."""
    s = torch.rand(c.shape[0], n, 2, generator=g) * 2 - 1
    a = torch.rand(c.shape[0], n, 2, generator=g) * 2 - 1
    return ModelBatch(s, a, c[:, None] * s[..., 0] - 0.1 * a.pow(2).sum(-1), s + 0.1 * a + 0.2 * c[:, None, None])


def test_meta_trained_model_identifies_a_held_out_task():
    """After 150 meta-steps on random tasks, two inner steps on 64 transitions of held-out tasks cut the prediction
    error of rewards and next states far below that of the unadapted context phi0 (measured: 0.146 -> 0.002 and
    0.018 -> 0.0004 with 300 steps; the thresholds leave room for other seeds and machines)."""
    g = torch.Generator().manual_seed(0)
    model = MierModel(2, 2, 2, (32, 32), generator=g)
    optim = torch.optim.Adam(model.parameters(), lr=3e-3)
    lrs = [0.1, 0.1]
    for _ in range(150):
        c = torch.rand(8, generator=g) * 2 - 1
        loss, _, _ = model.meta_loss(known_dynamics(c, 32, g), known_dynamics(c, 32, g), lrs, 10.0, 0.01)
        optim.zero_grad()
        loss.backward()
        optim.step()
    held_out = torch.tensor([0.7, -0.6])
    adapt, test = known_dynamics(held_out, 64, g), known_dynamics(held_out, 256, g)

    def errors(phi: torch.Tensor) -> tuple[float, float]:
        r, s = model.predict(test.obs, test.action, phi, sample=False)
        return float((r - test.reward).pow(2).mean()), float((s - test.next_obs).pow(2).mean())

    r0, s0 = errors(model.initial_context(2))
    r1, s1 = errors(model.adapt(adapt, lrs, 10.0))
    assert r1 < 0.2 * r0 and s1 < 0.2 * s0, (r0, r1, s0, s1)


# --------------------------------------------------------------------------------------------- runs


def tiny_mier(**extra: str):
    from metarelabel import apply_overrides, make_config
    from tests.test_config_cli import tiny_overrides

    over = {**tiny_overrides("mier"), "collect.num_steps_posterior": "0", "tensorboard": "false", **extra}
    return apply_overrides(make_config("point-robot", algo="mier"), over)


def test_mier_run_resumes_exactly_after_an_interrupt(tmp_path, monkeypatch):
    import importlib
    import os
    import signal

    from metarelabel.train import TrainingInterrupted, train
    from tests.test_reliability import rows

    train_mod = importlib.import_module("metarelabel.train")
    longer = {
        "collect.num_iterations": "4",
        "collect.num_train_steps_per_itr": "4",
        "checkpoint_every": "1",
        "eval.every": "10",
    }
    train(tiny_mier(**longer), run_dir=tmp_path / "ref", quiet=True)
    real_step = train_mod.Trainer.train_step
    calls = {"n": 0}

    def step_then_signal(self):
        real_step(self)
        calls["n"] += 1
        if calls["n"] == 10:  # iteration 2, step 2 of 4
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(train_mod.Trainer, "train_step", step_then_signal)
    with pytest.raises(TrainingInterrupted):
        train(tiny_mier(**longer), run_dir=tmp_path / "run", quiet=True)
    monkeypatch.setattr(train_mod.Trainer, "train_step", real_step)
    train(None, run_dir=tmp_path / "run", resume=True, quiet=True)
    assert rows(tmp_path / "run") == rows(tmp_path / "ref")
    header = (tmp_path / "ref" / "progress.csv").read_text().splitlines()[0]
    assert "train/model_loss_post_adapt" in header and "train/alpha" in header


def test_mier_collection_keeps_phi0_data_in_the_context_buffer_and_adapts_before_posterior_data(monkeypatch):
    from metarelabel.train import Trainer

    tr = Trainer.create(tiny_mier(**{"collect.num_extra_rl_steps_posterior": "40"}))
    seen = []
    real_infer = tr.agent.infer
    monkeypatch.setattr(tr.agent, "infer", lambda ctx: seen.append(1) or real_infer(ctx))
    tr.collect_iteration()  # initial 40 steps per task (2 episodes), then 2 tasks x (20 phi0 + 40 phi_T) steps
    h = tr.family.horizon
    assert tr.enc_buffer.sizes.sum() == 4 * 40 + 2 * 20  # the phi0 data only, nothing cleared
    assert tr.rl_buffer.sizes.sum() == 4 * 40 + 2 * 60
    # one inference before the first phi_T trajectory (MIER's flag), then one after each (the trainer's loop)
    assert len(seen) == 1 + 40 // h
    tr.iteration = 1  # no initial pool from here on
    tr.collect_iteration()
    assert tr.enc_buffer.sizes.sum() == 4 * 40 + 4 * 20
    seen.clear()
    monkeypatch.setattr(tr.agent, "adapt_before_posterior_phase", False)  # PEARL's: the first from the prior
    monkeypatch.setattr(tr.agent, "keep_context_history", False)
    tr.collect_iteration()
    assert len(seen) == 40 // h and tr.enc_buffer.sizes.sum() < 4 * 40 + 4 * 20


def test_extrapolation_modes_and_the_same_data_baseline_run_from_the_cli(tmp_path, capsys):
    import json

    from metarelabel import apply_overrides, make_config
    from metarelabel.extrapolate import main
    from metarelabel.train import train
    from tests.test_config_cli import tiny_overrides

    train(tiny_mier(), run_dir=tmp_path / "m", quiet=True)
    small = ["--epochs", "2", "--sac-steps-per-epoch", "3", "--relabel-interval", "2", "--rollout-batch-size", "40",
             "--model-steps", "2", "--adapt-steps", "40", "--batch-size", "16"]  # fmt: skip
    for mode in ("model", "off_policy", "none"):
        assert main([str(tmp_path / "m"), *small, "--relabel", mode]) == 0
        out = json.loads((tmp_path / "m" / f"extrapolation_{mode}.json").read_text())
        returns = np.asarray(out["returns"])
        assert returns.shape == (2, 3) and np.isfinite(returns).all()
        assert np.isfinite(out["val_nll_context"]).all()
    # the adapted context fits the test task's held-out 20% at least as well as phi0 does after 10 steps
    assert np.mean(out["val_nll_context"]) < np.mean(out["val_nll_phi0"])
    pearl = apply_overrides(make_config("point-robot", algo="pearl"), tiny_overrides("pearl"))
    train(pearl, run_dir=tmp_path / "p", quiet=True)
    assert main([str(tmp_path / "p"), *small]) == 0
    base = json.loads((tmp_path / "p" / "extrapolation_baseline.json").read_text())
    assert np.asarray(base["returns"]).shape == (2, 1) and base["method"] == "pearl"
    capsys.readouterr()
    assert main([str(tmp_path / "m"), "--relabel", "dyna"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "relabel" in err


def test_sac_update_target_uses_exp_log_alpha_and_discount_and_polyak_moves_target_by_tau():
    from metarelabel.agents.losses import flatten

    agent = tiny_agent(discount=0.5, soft_target_tau=0.1)
    with torch.no_grad():
        agent.log_alpha.fill_(0.7)
        for p in agent.target_qf.parameters():  # a target that differs from the critic
            p.add_(0.05)
    _, batch, _ = relabel_setup(joint=True)
    phi = torch.randn(2, 2, generator=torch.Generator().manual_seed(5))
    fb = flatten(batch, phi)
    g = torch.Generator().manual_seed(3)
    g_copy = torch.Generator().manual_seed(3)
    with torch.no_grad():
        nxt = torch.cat([fb.next_obs, fb.z], -1)
        out = agent.policy(nxt, generator=g_copy)
        q_next = agent.target_qf(torch.cat([nxt, out.action], -1)).squeeze(-1).numpy()
        soft_v = q_next.min(0) - np.exp(0.7) * out.log_prob.numpy()
        y = fb.reward.numpy() + (1.0 - fb.terminated.numpy()) * 0.5 * soft_v
    target_before = [p.detach().clone() for p in agent.target_qf.parameters()]
    info = agent.sac_update(batch, phi, generator=g)
    assert float(info["train/q_target"]) == pytest.approx(float(y.mean()), rel=1e-5)
    for t_new, t_old, q in zip(agent.target_qf.parameters(), target_before, agent.qf.parameters(), strict=True):
        torch.testing.assert_close(t_new.detach(), 0.9 * t_old + 0.1 * q.detach())


def test_extrapolation_settings_are_read_as_their_types_with_clear_errors(tmp_path, capsys):
    """The command line's settings are coerced as config overrides are; a bad value is refused before any work,
    naming the setting and what it expected."""
    from dataclasses import fields

    from metarelabel.extrapolate import ExtrapolationConfig, _parse_cfg, main

    none = {f.name: None for f in fields(ExtrapolationConfig)}
    cfg = _parse_cfg({**none, "epochs": "3", "model_lr": "1e-4", "sample_model": "false", "relabel": "none"})
    assert (cfg.epochs, cfg.model_lr, cfg.sample_model, cfg.relabel) == (3, 1e-4, False, "none")
    assert cfg.adapt_steps == ExtrapolationConfig.adapt_steps
    for flag, value, message in [
        ("--epochs", "x", "epochs: expected an integer"),
        ("--sample-model", "maybe", "sample_model: expected a boolean"),
        ("--real-ratio", "1.5", "real_ratio"),
    ]:
        assert main([str(tmp_path / "nothing"), flag, value]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err


# --------------------------------------------------------------------------------------------- presets

REFERENCE_ENV_CONFIGS = {
    # mier_public configs/envs/{benchmarks,ood}/*.json: num_train_epochs, actor/critic arch, num_sample_steps_prior,
    # num_sample_steps_updated_context, num_sample_steps_for_adaptation, initial_exploration_repeats
    "cheetah-vel": (400, (300, 3), 400, 600, 200, 5),
    "cheetah-dir": (500, (300, 3), 1000, 1000, 1000, 2),
    "ant-dir": (600, (300, 3), 400, 600, 400, 5),
    "humanoid-dir": (200, (300, 3), 400, 600, 400, 1),
    "walker2d-params": (1000, (300, 3), 400, 600, 400, 5),
    "cheetah-negated-joints": (400, (256, 2), 400, 600, 400, 5),
    "ant-negated-joints": (600, (256, 2), 400, 600, 200, 5),
}


@pytest.mark.parametrize("family", sorted(REFERENCE_ENV_CONFIGS))
def test_mier_paper_presets_take_the_reference_env_configs(family):
    """Epochs, SAC widths, steps per epoch (5 task draws: a 2-task family draws each task once with 2.5x the
    steps, since our trainer draws without replacement), initial exploration and the D_adapt / D_eval size."""
    from metarelabel import make_config
    from metarelabel.config.validate import validate
    from metarelabel.envs.registry import make_family

    epochs, (width, depth), prior, updated, adapt, repeats = REFERENCE_ENV_CONFIGS[family]
    cfg = make_config(family, preset="paper", algo="mier")
    validate(cfg)
    c, a = cfg.collect, cfg.agent
    n_train = make_family(family).default_n_train
    assert c.num_tasks_sample == min(5, n_train) <= n_train
    assert c.num_iterations == epochs and (a.net_size, a.n_layers) == (width, depth)
    assert c.num_tasks_sample * c.num_steps_prior == 5 * prior and c.num_steps_posterior == 0
    assert c.num_tasks_sample * c.num_extra_rl_steps_posterior == 5 * updated
    assert c.num_initial_steps == repeats * prior
    assert c.batch_size == c.embedding_batch_size == adapt
    assert (c.num_train_steps_per_itr, c.meta_batch) == (1000, 10)
    assert a.context_dim == (10 if family == "cheetah-negated-joints" else 5)
