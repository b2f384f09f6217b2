"""Oracle tests of the posterior: product of Gaussians, its masked and online (running) forms, sampling and the
prior, each against the closed form written here in plain NumPy."""

from __future__ import annotations

import numpy as np
import torch

from metarelabel.agents.posterior import (
    MIN_VAR,
    OnlinePosterior,
    Posterior,
    encode_posterior,
    prior,
    product_of_gaussians,
)

CPU = torch.device("cpu")


def softplus(x: np.ndarray) -> np.ndarray:
    return np.log1p(np.exp(x))


def pog(mu: np.ndarray, var: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closed form per task: ``1/s^2 = sum_n 1/s_n^2 (+1 for an empty context)``, ``m = s^2 sum_n m_n / s_n^2``."""
    var = np.maximum(var, MIN_VAR)
    m = np.ones(mu.shape[:2], bool) if mask is None else mask
    out_m, out_v = np.zeros((mu.shape[0], mu.shape[2])), np.zeros((mu.shape[0], mu.shape[2]))
    for t in range(mu.shape[0]):
        if not m[t].any():
            out_m[t], out_v[t] = 0.0, 1.0
            continue
        prec = (1.0 / var[t][m[t]]).sum(0)
        out_v[t] = 1.0 / prec
        out_m[t] = out_v[t] * (mu[t][m[t]] / var[t][m[t]]).sum(0)
    return out_m, out_v


def _factors(seed: int, t: int = 3, n: int = 6, d: int = 2) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(t, n, d)), rng.uniform(0.05, 3.0, size=(t, n, d))


def test_product_of_gaussians_matches_closed_form():
    mu, var = _factors(0)
    post = product_of_gaussians(torch.tensor(mu), torch.tensor(var))
    m, v = pog(mu, var)
    np.testing.assert_allclose(post.mean.numpy(), m, rtol=1e-10)
    np.testing.assert_allclose(post.var.numpy(), v, rtol=1e-10)
    # by hand: N(2, 1) * N(4, 3) -> var 3/4, mean 3/4 * (2 + 4/3) = 2.5
    hand = product_of_gaussians(torch.tensor([[[2.0], [4.0]]]), torch.tensor([[[1.0], [3.0]]]))
    np.testing.assert_allclose(hand.mean.numpy(), [[2.5]], rtol=1e-6)
    np.testing.assert_allclose(hand.var.numpy(), [[0.75]], rtol=1e-6)


def test_masked_product_ignores_factors_and_an_empty_context_is_the_prior():
    mu, var = _factors(1, t=4)
    mask = np.array([[1, 0, 1, 1, 0, 0], [0] * 6, [1] * 6, [0, 0, 0, 0, 0, 1]], bool)
    post = product_of_gaussians(torch.tensor(mu), torch.tensor(var), torch.tensor(mask))
    m, v = pog(mu, var, mask)
    np.testing.assert_allclose(post.mean.numpy(), m, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(post.var.numpy(), v, rtol=1e-10)
    np.testing.assert_allclose(post.var.numpy()[1], 1.0)


def test_tiny_variances_are_clamped_as_the_reference():
    mu = np.array([[[1.0], [3.0]]])
    var = np.array([[[0.0], [1.0]]])
    post = product_of_gaussians(torch.tensor(mu), torch.tensor(var))
    m, v = pog(mu, var)
    np.testing.assert_allclose(post.mean.numpy(), m)
    np.testing.assert_allclose(post.var.numpy(), v)


def test_encode_posterior_uses_softplus_variances_or_the_mean_embedding():
    rng = np.random.default_rng(2)
    out = rng.normal(size=(2, 5, 4))
    post = encode_posterior(torch.tensor(out), 2, information_bottleneck=True)
    m, v = pog(out[..., :2], softplus(out[..., 2:]))
    np.testing.assert_allclose(post.mean.numpy(), m, rtol=1e-9)
    np.testing.assert_allclose(post.var.numpy(), v, rtol=1e-9)
    assert not post.point_estimate
    point = encode_posterior(torch.tensor(out[..., :2]), 2, information_bottleneck=False)
    np.testing.assert_allclose(point.mean.numpy(), out[..., :2].mean(1))
    assert point.point_estimate and float(point.var.abs().sum()) == 0.0


def test_online_posterior_equals_the_closed_form_of_all_factors_seen():
    rng = np.random.default_rng(3)
    chunks = [rng.normal(size=(3, k, 4)).astype(np.float32) for k in (2, 5, 3)]
    masks = [rng.random((3, c.shape[1])) < 0.7 for c in chunks]
    masks[0][2] = False  # task 2 gets nothing from the first chunk
    online = OnlinePosterior(3, 2, True, CPU)
    before = online.posterior()
    np.testing.assert_allclose(before.mean.numpy(), 0.0)
    np.testing.assert_allclose(before.var.numpy(), 1.0)
    for i, (c, m) in enumerate(zip(chunks, masks, strict=True)):
        online.add(torch.from_numpy(c), torch.from_numpy(m))
        allc = np.concatenate(chunks[: i + 1], 1).astype(np.float64)
        allm = np.concatenate(masks[: i + 1], 1)
        em, ev = pog(allc[..., :2], softplus(allc[..., 2:]), allm)
        got = online.posterior()
        np.testing.assert_allclose(got.mean.numpy(), em, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(got.var.numpy(), ev, rtol=2e-5, atol=1e-7)


def test_online_posterior_without_bottleneck_is_the_running_mean_embedding():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(2, 3, 2)).astype(np.float32), rng.normal(size=(2, 4, 2)).astype(np.float32)
    ma = np.array([[1, 1, 0], [0, 0, 0]], bool)
    mb = np.array([[0, 1, 1, 1], [1, 0, 0, 1]], bool)
    online = OnlinePosterior(2, 2, False, CPU)
    online.add(torch.from_numpy(a), torch.from_numpy(ma))
    first = online.posterior()
    np.testing.assert_allclose(first.mean.numpy()[0], a[0, :2].mean(0), rtol=1e-6)
    np.testing.assert_allclose(first.mean.numpy()[1], 0.0)  # empty: the prior
    np.testing.assert_allclose(first.var.numpy(), [[0, 0], [1, 1]])
    assert not first.point_estimate  # one task is still at the prior
    online.add(torch.from_numpy(b), torch.from_numpy(mb))
    both = online.posterior()
    np.testing.assert_allclose(both.mean.numpy()[0], np.concatenate([a[0, :2], b[0, 1:]]).mean(0), rtol=1e-6)
    np.testing.assert_allclose(both.mean.numpy()[1], b[1, [0, 3]].mean(0), rtol=1e-6)
    assert both.point_estimate and float(both.var.abs().sum()) == 0.0


def test_sample_is_mean_plus_standard_deviation_times_noise_and_the_prior_is_unit():
    mean = torch.tensor([[1.0, -2.0], [0.5, 0.0]])
    var = torch.tensor([[4.0, 0.25], [1.0, 9.0]])
    eps = torch.randn(2, 2, generator=torch.Generator().manual_seed(7))
    z = Posterior(mean, var).sample(torch.Generator().manual_seed(7))
    np.testing.assert_allclose(z.numpy(), mean.numpy() + np.sqrt(var.numpy()) * eps.numpy(), rtol=1e-6)
    np.testing.assert_allclose(Posterior(mean, var, point_estimate=True).sample().numpy(), mean.numpy())
    p = prior(3, 2, CPU)
    np.testing.assert_array_equal(p.mean.numpy(), np.zeros((3, 2)))
    np.testing.assert_array_equal(p.var.numpy(), np.ones((3, 2)))


def test_sample_in_double_precision_draws_double_noise():
    mean = torch.tensor([[0.3, -1.0]], dtype=torch.float64)
    var = torch.tensor([[2.0, 0.5]], dtype=torch.float64)
    eps = torch.randn(1, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    z = Posterior(mean, var).sample(torch.Generator().manual_seed(3))
    assert z.dtype == torch.float64
    np.testing.assert_allclose(z.numpy(), mean.numpy() + np.sqrt(var.numpy()) * eps.numpy(), rtol=1e-12)


def test_detach_keeps_values_and_kind_and_drops_the_graph():
    mean = torch.tensor([[1.0, 2.0]], requires_grad=True)
    var = torch.tensor([[0.5, 3.0]], requires_grad=True)
    for point in (False, True):
        d = Posterior(mean * 2, var + 1, point_estimate=point).detach()
        np.testing.assert_array_equal(d.mean.numpy(), [[2.0, 4.0]])
        np.testing.assert_array_equal(d.var.numpy(), [[1.5, 4.0]])
        assert d.point_estimate is point and not d.mean.requires_grad and not d.var.requires_grad


def test_online_mean_embedding_of_a_single_transition_is_that_embedding():
    online = OnlinePosterior(1, 3, False, CPU)
    e = torch.tensor([[[0.5, -2.0, 4.0], [9.0, 9.0, 9.0]]])
    online.add(e, torch.tensor([[True, False]]))
    np.testing.assert_allclose(online.posterior().mean.numpy(), [[0.5, -2.0, 4.0]])
