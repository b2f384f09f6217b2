"""PEARL's amortised posterior over the latent task variable, vectorised over tasks.

Each context transition ``c_n`` gives a Gaussian factor ``N(mu_n, sigma_n^2)``; the posterior is their product
(the information bottleneck of PEARL, §4.1 of Rakelly et al. 2019)::

    sigma^2 = 1 / sum_n (1 / sigma_n^2),      mu = sigma^2 * sum_n (mu_n / sigma_n^2)

computed for all tasks at once over the ``[T, N, latent]`` factors. Without the bottleneck the posterior is a point
estimate: the mean of the encoder outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

MIN_VAR = 1e-7  # the reference clamps each factor's variance here


@dataclass(frozen=True)
class Posterior:
    """Diagonal Gaussian ``q(z | c)`` per task: ``mean`` and ``var`` are ``[T, latent]``."""

    mean: torch.Tensor
    var: torch.Tensor
    point_estimate: bool = False
    """True without the information bottleneck: ``var`` is zero and ``sample`` returns ``mean``."""

    def sample(self, generator: torch.Generator | None = None, eps: torch.Tensor | None = None) -> torch.Tensor:
        """Reparameterised draw ``[T, latent]`` (gradients flow into ``mean`` and ``var``).

        ``eps``: the standard-normal noise to use instead of drawing it from ``generator`` (same shape as
        ``mean``; the seed-batched update draws every run's noise outside its vectorised step).
        """
        if self.point_estimate:
            return self.mean
        if eps is None:
            eps = torch.randn(self.mean.shape, generator=generator, device=self.mean.device, dtype=self.mean.dtype)
        return self.mean + self.var.sqrt() * eps

    def kl_to_unit(self) -> torch.Tensor:
        """``[T]``: ``KL(N(mean, var) || N(0, I))`` summed over latent dimensions."""
        return 0.5 * (self.var + self.mean.pow(2) - 1.0 - self.var.log()).sum(-1)

    def detach(self) -> Posterior:
        return Posterior(self.mean.detach(), self.var.detach(), self.point_estimate)


def prior(n_tasks: int, latent_dim: int, device: torch.device) -> Posterior:
    """The unit Gaussian prior for ``n_tasks`` tasks."""
    return Posterior(torch.zeros(n_tasks, latent_dim, device=device), torch.ones(n_tasks, latent_dim, device=device))


def product_of_gaussians(mu: torch.Tensor, var: torch.Tensor, mask: torch.Tensor | None = None) -> Posterior:
    """Combine per-transition Gaussian factors.

    Args:
        mu, var: ``[..., T, N, latent]`` factor means and variances (leading dimensions are kept).
        mask: optional ``[..., T, N]`` bool; masked-out factors are ignored. A task with no factor gets the unit prior.

    Returns:
        The product posterior, ``[T, latent]``.
    """
    var = var.clamp_min(MIN_VAR)
    prec = var.reciprocal()
    if mask is not None:
        prec = prec * mask.unsqueeze(-1).to(prec.dtype)
        # the prior N(0, I) as one extra factor keeps empty contexts well defined; only used when masking
        prec_sum = prec.sum(-2) + (~mask.any(-1)).unsqueeze(-1).to(prec.dtype)
    else:
        prec_sum = prec.sum(-2)
    post_var = prec_sum.reciprocal()
    post_mean = post_var * (mu * prec).sum(-2)
    return Posterior(post_mean, post_var)


def encode_posterior(encoder_out: torch.Tensor, latent_dim: int, information_bottleneck: bool) -> Posterior:
    """Turn encoder outputs ``[T, N, 2*latent]`` (or ``[T, N, latent]``) into the posterior ``[T, latent]``.

    Leading dimensions before ``T`` (the run dimension of the seed-batched step) are kept.
    """
    if information_bottleneck:
        mu = encoder_out[..., :latent_dim]
        var = F.softplus(encoder_out[..., latent_dim:])
        return product_of_gaussians(mu, var)
    mean = encoder_out.mean(-2)
    return Posterior(mean, torch.zeros_like(mean), point_estimate=True)


class OnlinePosterior:
    """Running product of Gaussian factors for contexts that grow one trajectory at a time.

    Because PEARL's posterior is a product over per-transition factors, adding a trajectory only adds its factors'
    precisions and precision-weighted means: the accumulated context is never re-encoded (the reference re-encodes
    the whole, growing context after every trajectory). Without the information bottleneck it keeps a running
    sum and count of embeddings instead.

    Args:
        n_tasks: number of parallel contexts ``T``.
        latent_dim: size of z.
        information_bottleneck: whether factors are Gaussians (True) or point embeddings (False).
    """

    def __init__(self, n_tasks: int, latent_dim: int, information_bottleneck: bool, device: torch.device) -> None:
        self.latent_dim = latent_dim
        self.ib = information_bottleneck
        self.prec_sum = torch.zeros(n_tasks, latent_dim, device=device)
        self.weighted_mean_sum = torch.zeros(n_tasks, latent_dim, device=device)
        self.count = torch.zeros(n_tasks, 1, device=device)

    def add(self, encoder_out: torch.Tensor, mask: torch.Tensor) -> None:
        """Add factors ``[T, N, enc_out]`` of the transitions where ``mask`` ``[T, N]`` is True."""
        m = mask.unsqueeze(-1).to(encoder_out.dtype)
        self.count += m.sum(1)
        if self.ib:
            mu = encoder_out[..., : self.latent_dim]
            prec = F.softplus(encoder_out[..., self.latent_dim :]).clamp_min(MIN_VAR).reciprocal() * m
            self.prec_sum += prec.sum(1)
            self.weighted_mean_sum += (prec * mu).sum(1)
        else:
            self.weighted_mean_sum += (encoder_out * m).sum(1)

    def posterior(self) -> Posterior:
        """The current posterior; the unit prior for tasks with no context yet."""
        empty = self.count == 0
        if self.ib:
            prec = self.prec_sum + empty.to(self.prec_sum.dtype)
            var = prec.reciprocal()
            return Posterior(var * self.weighted_mean_sum, torch.where(empty, torch.ones_like(var), var))
        mean = self.weighted_mean_sum / self.count.clamp_min(1.0)
        prior_var = empty.to(mean.dtype).expand_as(mean)
        return Posterior(mean, prior_var, point_estimate=not bool(empty.any()))
