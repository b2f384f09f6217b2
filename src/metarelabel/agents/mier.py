"""MIER (Mendonca et al.): meta-trained model identification, and SAC on the identified context.

The agent's task belief is a *context* ``phi``: ``prior`` is ``phi0`` (zero by default), ``infer`` adapts ``phi`` by
the model's inner loop (:meth:`~metarelabel.models.mier_model.ContextModel.adapt`) on the context transitions, so
that adaptation is gradient descent and keeps improving with more data and steps (the paper's "consistency").
The policy and the twin critics read ``[s, phi]``; ``phi`` enters them as a value, with no gradient from the RL
loss into the model (REFERENCE Part B §1.3).

One :meth:`MierAgent.update` is the reference's training iteration (§1.4): one model meta-step (second order through
the inner loop on the context batch = ``D_adapt``, NLL on the RL batch = ``D_eval`` at ``phi_T``) and one SAC step on
the RL batch with each task's ``phi_T`` appended. Test-time extrapolation (continued adaptation and cross-task
relabeling) is :mod:`metarelabel.extrapolate`. ``docs/mier.md`` lists every decision.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from metarelabel.agents.base import Action, Agent
from metarelabel.agents.losses import flatten
from metarelabel.agents.networks import EnsembleMLP, TanhGaussianPolicy
from metarelabel.agents.sac_losses import policy_loss, temperature_loss, twin_q_loss
from metarelabel.config.schema import ConfigError, in_unit_interval, non_negative, positive
from metarelabel.data.types import TorchMetaBatch, TorchTransitions
from metarelabel.models.mier_model import MierModel, ModelBatch


@dataclass(frozen=True)
class MierConfig:
    """MIER's model, inner loop and SAC (REFERENCE Part B §1.1-1.3; the defaults are the reference's)."""

    context_dim: int = 5
    """Size of the task context phi (the reference: 5; 10 for cheetah-negated-joints)."""
    model_hidden: tuple[int, ...] = (200, 200, 200, 200)
    """Hidden widths of the model's leaky-ReLU trunk."""
    joint_model: bool = True
    """One meta-trained model of reward and state change (dynamics-varying families); False: a meta-trained reward
    model plus a context-free state model trained by plain regression (reward-only families). Presets set it."""
    learn_initial_context: bool = False
    """Meta-learn phi0 with theta (the paper's text); False keeps phi0 = 0 fixed (the reference code)."""
    fast_adapt_lr: float = 0.01
    """Step size of the inner loop on phi."""
    fast_adapt_steps: int = 2
    """Gradient steps of the inner loop (meta-training, collection and evaluation)."""
    inner_grad_clip: float = 10.0
    """Each task's gradient in phi is rescaled to this norm where it exceeds it."""
    model_lr: float = 1e-3
    """Adam learning rate of the model (theta, the log-variance bounds, and phi0 when learned)."""
    outer_grad_clip: float = 10.0
    """The meta-gradient of the context model's trunk (all its layers as one vector), and that of each head's
    log-variance bound, is rescaled to this norm where it exceeds it (the reference's clip; the separate mode's state
    model is not clipped, as there)."""
    logvar_bound_weight: float = 0.01
    """Weight of sum(max_logvar) - sum(min_logvar) in the model loss (PETS)."""
    net_size: int = 300
    """Width of every hidden layer of the policy and the twin Q."""
    n_layers: int = 3
    """Number of hidden layers of the policy and the twin Q."""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy."""
    qf_lr: float = 3e-4
    """Adam learning rate of the twin Q."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log(alpha), the entropy temperature."""
    target_entropy: float = -1.0
    """Entropy target of the temperature (the reference hard-codes -1, not -|A|)."""
    rl_reward_scale: float = 1.0
    """Multiplier of the reward in the critics' target (the reference: 1)."""
    discount: float = 0.99
    """Discount factor gamma."""
    soft_target_tau: float = 0.005
    """Polyak rate of the target critics (updated every SAC step)."""
    init: Literal["rlkit", "fan_in"] = "rlkit"
    """Hidden-layer init of the policy and critics (``agents/networks.py``); the model uses Xavier-uniform."""

    def check(self) -> None:
        """Raise :class:`ConfigError` ``"<field>: <what is wrong>"`` for an out-of-range setting."""
        for name in (
            "context_dim",
            "fast_adapt_lr",
            "inner_grad_clip",
            "model_lr",
            "outer_grad_clip",
            "net_size",
            "n_layers",
            "policy_lr",
            "qf_lr",
            "alpha_lr",
            "rl_reward_scale",
        ):
            positive(name, getattr(self, name))
        non_negative("fast_adapt_steps", self.fast_adapt_steps)
        non_negative("logvar_bound_weight", self.logvar_bound_weight)
        in_unit_interval("discount", self.discount)
        if not self.model_hidden:
            raise ConfigError("model_hidden: needs at least one hidden layer")
        for i, h in enumerate(self.model_hidden):
            positive(f"model_hidden[{i}]", h)
        if not 0.0 < self.soft_target_tau <= 1.0:
            raise ConfigError(f"soft_target_tau: must be in (0, 1], got {self.soft_target_tau!r}")
        if self.init not in ("rlkit", "fan_in"):
            raise ConfigError(f"init: must be 'rlkit' or 'fan_in', got {self.init!r}")


@dataclass(frozen=True)
class ContextBelief:
    """A point belief: the context ``phi`` ``[T, context_dim]`` of each task (sampling returns it)."""

    phi: torch.Tensor

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.phi


def model_batch(t: TorchTransitions, mask: torch.Tensor | None = None) -> ModelBatch:
    """The model's view of ``[T, N, ...]`` transitions."""
    return ModelBatch(t.obs, t.action, t.reward, t.next_obs, mask)


class MierAgent(Agent):
    """MIER's model (:class:`~metarelabel.models.mier_model.MierModel`), tanh-Gaussian policy, twin Q and target
    twin Q on ``[s, phi]``, entropy temperature, and their Adam optimizers.

    Args:
        obs_dim, action_dim: sizes of the family's spaces.
        cfg: :class:`MierConfig`.
        device: where every module lives.
        generator: RNG of every initial weight.
    """

    config_class = MierConfig
    optimizer_names = ("model_optim", "sac_optim")
    requires = frozenset({"termination_fn"})  # test-time model rollouts take `done` from the family's function
    keep_context_history = True  # the context buffer is MIER's pre-adaptation buffer: all phi0 data
    adapt_before_posterior_phase = True  # posterior-phase data is collected with phi_T from its first trajectory

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        cfg: MierConfig,
        device: torch.device,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.action_dim, self.latent_dim = obs_dim, action_dim, cfg.context_dim
        c = cfg.context_dim
        self.model = MierModel(
            obs_dim, action_dim, c, cfg.model_hidden, cfg.joint_model, cfg.learn_initial_context, generator
        )
        hidden = [cfg.net_size] * cfg.n_layers
        self.policy = TanhGaussianPolicy(obs_dim + c, action_dim, hidden, generator, init=cfg.init)
        self.qf = EnsembleMLP(2, obs_dim + c + action_dim, 1, hidden, generator, init=cfg.init)
        self.target_qf = copy.deepcopy(self.qf)  # a hard copy at the start (the reference's are fresh weights)
        self.target_qf.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros(()))  # alpha0 = 1 (the reference's unused log_alpha_init=-1)
        self.to(device)
        self.device = device
        self.model_optim = torch.optim.Adam(self.model.parameters(), lr=cfg.model_lr)
        self.sac_optim = torch.optim.Adam(
            [
                {"params": list(self.qf.parameters()), "lr": cfg.qf_lr},
                {"params": list(self.policy.parameters()), "lr": cfg.policy_lr},
                {"params": [self.log_alpha], "lr": cfg.alpha_lr},
            ]
        )

    # ------------------------------------------------------------------ beliefs

    @property
    def inner_lrs(self) -> list[float]:
        """The inner loop's step sizes during meta-training, collection and evaluation."""
        return [self.cfg.fast_adapt_lr] * self.cfg.fast_adapt_steps

    def prior(self, n_tasks: int) -> ContextBelief:
        return ContextBelief(self.model.initial_context(n_tasks).detach())

    def infer(self, context: TorchTransitions, mask: torch.Tensor | None = None) -> ContextBelief:
        """``phi`` adapted by the inner loop on each task's ``[T, N, ...]`` context (``mask``: valid rows)."""
        phi = self.model.adapt(model_batch(context, mask), self.inner_lrs, self.cfg.inner_grad_clip)
        return ContextBelief(phi)

    def online_belief(self, n: int) -> MierOnlineBelief:
        return MierOnlineBelief(self, n)

    # ------------------------------------------------------------------ acting

    def act(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> Action:
        """Actions of ``pi(a | s, phi)`` for ``obs`` ``[n, obs_dim]`` and contexts ``z`` ``[n, context_dim]``."""
        with torch.no_grad():
            out = self.policy(torch.cat([obs, z], -1), deterministic=deterministic, generator=generator)
            lp = torch.zeros_like(out.log_prob) if deterministic else out.log_prob
            return Action(out.action, lp, out.pre_tanh)

    def log_prob(self, obs: torch.Tensor, z: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
        return self.policy.log_prob(torch.cat([obs, z], -1), pre_tanh)

    # ------------------------------------------------------------------ training

    def update(self, batch: TorchMetaBatch, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One model meta-step and one SAC step (REFERENCE Part B §1.4, step 3).

        Args:
            batch: ``batch.context`` ``[T, N, ...]`` = D_adapt (pre-adaptation data), ``batch.rl`` ``[T, B, ...]`` =
                D_eval (all of the task's data); the same tasks in the same order.
            generator: RNG of the SAC action samples.
        """
        info = self.model_update(batch.context, batch.rl)
        phi_t = info.pop("phi_t")
        info.update(self.sac_update(batch.rl, phi_t, generator))
        info["train/phi_norm"] = torch.linalg.vector_norm(phi_t, dim=-1).mean()
        return info

    def model_update(self, adapt: TorchTransitions, evaluate: TorchTransitions) -> dict[str, torch.Tensor]:
        """One Adam step on the second-order meta-loss; returns diagnostics and ``phi_t`` ``[T, C]`` (detached)."""
        cfg = self.cfg
        loss, phi_t, info = self.model.meta_loss(
            model_batch(adapt), model_batch(evaluate), self.inner_lrs, cfg.inner_grad_clip, cfg.logvar_bound_weight
        )
        self.model_optim.zero_grad(set_to_none=True)
        loss.backward()
        # the trunk's gradient clipped to a global norm, each log-variance bound's on its own (the reference's)
        self.model.clip_meta_gradient_(cfg.outer_grad_clip)
        self.model_optim.step()
        return {**info, "train/model_loss": loss.detach(), "phi_t": phi_t}

    def sac_update(
        self, rl: TorchTransitions, phi: torch.Tensor, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """One SAC step on ``rl`` ``[T, B, ...]`` with each task's context ``phi`` ``[T, C]`` appended to ``s`` and
        ``s'``. All three losses are computed from the same parameters before any step (softlearning's single
        session run); they share no parameters, so one backward serves them."""
        cfg = self.cfg
        fb = flatten(rl, phi.detach())
        alpha = self.log_alpha.detach().exp()
        q_loss, info = twin_q_loss(
            self.qf, self.target_qf, self.policy, fb, alpha, cfg.discount, cfg.rl_reward_scale, generator
        )
        out = self.policy(torch.cat([fb.obs, fb.z], -1), generator=generator)
        pi_loss, pi_info = policy_loss(out, self.qf, fb.obs, fb.z, alpha)
        a_loss, a_info = temperature_loss(self.log_alpha, out.log_prob, cfg.target_entropy)
        self.sac_optim.zero_grad(set_to_none=True)
        (q_loss + pi_loss + a_loss).backward()
        self.sac_optim.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target_qf.parameters()), list(self.qf.parameters()), cfg.soft_target_tau)
        return {**info, **pi_info, **a_info}

    # ------------------------------------------------------------------ state


class MierOnlineBelief:
    """The context of ``n`` parallel episodes, re-identified from everything observed so far.

    Unlike PEARL's running product, a new trajectory cannot be folded into a summary: :meth:`current` runs the inner
    loop from ``phi0`` on all the context gathered (padded steps masked out).
    """

    def __init__(self, agent: MierAgent, n: int) -> None:
        self.agent = agent
        self.n = n
        self.parts: list[tuple[TorchTransitions, torch.Tensor]] = []

    def observe(self, context: TorchTransitions, valid: torch.Tensor) -> None:
        self.parts.append((context, valid.float()))

    def current(self) -> ContextBelief:
        if not self.parts:
            return self.agent.prior(self.n)
        fields = ("obs", "action", "reward", "next_obs")
        cat = {f: torch.cat([getattr(c, f) for c, _ in self.parts], 1) for f in fields}
        mask = torch.cat([v for _, v in self.parts], 1)
        return ContextBelief(
            self.agent.model.adapt(
                ModelBatch(cat["obs"], cat["action"], cat["reward"], cat["next_obs"], mask),
                self.agent.inner_lrs,
                self.agent.cfg.inner_grad_clip,
            )
        )
