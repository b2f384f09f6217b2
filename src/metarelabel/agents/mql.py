"""MQL, meta-Q-learning (Fakoor et al., ICLR 2020): multi-task TD3 with a recurrent history context, adapted at
test time by propensity-weighted off-policy updates on the meta-training data.

**Meta-training** is TD3 on every task's data with a context: a GRU (one layer, ``context_hidden`` units) reads the
last ``history_length`` transitions ``(a, r, s)`` of the current episode, zero-padded at its start, and its output
is concatenated with the observation in the actor and in the critic (each has its own GRU, the twin Q heads share
the critic's). The "latent" the agent acts with is that history window itself, ``[n, H * (action + 1 + obs)]``:
the prior and every belief are the empty (zero) window, and :meth:`MQLAgent.advance` shifts the window after every
step of a rollout. Training batches carry the windows in ``Transitions.history`` (``relabel/mql_history.py``).

**Adaptation** (:meth:`MQLAgent.adapt`, the evaluation calls it after a run's exploration trajectories; the
weights and optimizers are restored after the run):

1. the new task's transitions ``D_new`` (the exploration trajectories) and ``|D_new| / N_train + 2`` transitions of
   every train task; features ``x`` = the meta-trained actor GRU's output (``propensity_context``; with the
   observation if ``enable_beta_obs_cxt``);
2. an L2-regularised logistic regression, label ``+1`` = train, ``-1`` = new, fitted by L-BFGS on scikit-learn's
   objective ``C * sum log(1 + exp(-y f(x))) + |w|^2 / 2`` (``C = lam_csc``, intercept not penalised);
3. propensity ``beta(x) = exp(-f(x))`` with ``f >= -beta_clip`` (so ``beta <= e^beta_clip``), then ``beta < 0.1 -> 0``;
4. ``ESS = (sum beta)^2 / (n sum beta^2)`` on the classifier's train samples; with ``use_ess_clipping`` the
   proximal coefficient is ``1 - ESS`` (``prox_coef`` if not finite), else ``prox_coef`` (every released script);
5. both Adam states reset; ``snap_iter_nums`` TD3 steps on ``D_new`` alone (one batch, unweighted), then
   ``main_snap_iter_nums`` TD3 steps on ``sample_mult * adapt_batch_size`` meta-training transitions with the
   beta-weighted critic and actor losses plus ``lambda * |theta - theta_meta|^2`` on the actor and the critic.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import nn

from metarelabel.agents.base import Action, Agent
from metarelabel.agents.networks import MLP, EnsembleMLP
from metarelabel.config.schema import ConfigError, in_unit_interval, non_negative, positive
from metarelabel.data.types import TorchMetaBatch, TorchTransitions, Transitions

_PRE_TANH_BOUND = 1.0 - 1e-6
"""Actions are stored as ``tanh(pre_tanh)``; clipped actions sit this close to the bound."""


@dataclass(frozen=True)
class MQLConfig:
    """MQL's networks, TD3 and test-time adaptation.

    The defaults are the reference's released cheetah-vel command (``run_script.py::cheetah_vel``: 300-300 nets, a
    15-unit context GRU over 20 steps, exploration and target noise 0.3, lr 1e-3, beta clip 1, C 0.1, 10 + 100
    adaptation steps on 5 x 256 transitions). ``paper`` presets of the other families with a released command take
    that command's values (``config/presets_mql.py``).
    """

    net_size: int = 300
    """Hidden units per layer of the actor and the critic."""
    n_layers: int = 2
    """Hidden layers of the actor and the critic."""
    context_hidden: int = 15
    """GRU units of the history context (hiddens_conext)."""
    history_length: int = 20
    """Transitions (a, r, s) of the current episode the GRU reads (zero-padded at the episode's start)."""
    lr: float = 1e-3
    """Adam learning rate of the actor and the critic (meta-training and adaptation)."""
    discount: float = 0.99
    """Discount factor."""
    soft_target_tau: float = 0.005
    """Polyak rate of the target networks."""
    policy_delay: int = 2
    """Critic steps per actor (and target) step."""
    target_noise: float = 0.3
    """Std of the target policy smoothing noise (policy_noise)."""
    noise_clip: float = 0.5
    """Clip of the target policy smoothing noise."""
    expl_noise: float = 0.3
    """Std of the Gaussian exploration noise added to the actor's action when acting stochastically."""
    beta_clip: float = 1.0
    """The classifier logit is clamped at >= -beta_clip, so beta <= exp(beta_clip)."""
    beta_cutoff: float = 0.1
    """Propensity weights below this are set to 0."""
    lam_csc: float = 0.1
    """C (inverse L2 strength) of the logistic propensity classifier."""
    enable_beta_obs_cxt: bool = False
    """Classifier features: the context feature concatenated with the observation (true) or the context only."""
    propensity_context: Literal["actor", "critic"] = "actor"
    """Whose meta-trained GRU gives the classifier's context feature: the actor's (the reference's
    ``actor.get_conext_feats``) or the critic's."""
    snap_iter_nums: int = 10
    """Adaptation TD3 steps on the new task's data alone."""
    main_snap_iter_nums: int = 100
    """Adaptation TD3 steps on propensity-weighted meta-training data."""
    sample_mult: int = 5
    """The main adaptation phase's batch is sample_mult * adapt_batch_size transitions."""
    adapt_batch_size: int = 256
    """Base batch size of the main adaptation phase."""
    prox_coef: float = 0.1
    """Coefficient lambda of the proximal term |theta - theta_meta|^2 (fixed unless use_ess_clipping)."""
    use_ess_clipping: bool = False
    """lambda = 1 - ESS of the propensity weights (off in every released script)."""

    def check(self) -> None:
        for name in ("net_size", "n_layers", "context_hidden", "history_length", "lr", "policy_delay"):
            positive(name, getattr(self, name))
        for name in ("sample_mult", "adapt_batch_size", "lam_csc"):
            positive(name, getattr(self, name))
        for name in ("target_noise", "noise_clip", "expl_noise", "beta_clip", "beta_cutoff", "prox_coef"):
            non_negative(name, getattr(self, name))
        for name in ("snap_iter_nums", "main_snap_iter_nums"):
            non_negative(name, getattr(self, name))
        in_unit_interval("discount", self.discount)
        if self.propensity_context not in ("actor", "critic"):
            raise ConfigError(f"propensity_context: must be actor or critic, got {self.propensity_context!r}")
        if not 0.0 < self.soft_target_tau <= 1.0:
            raise ConfigError(f"soft_target_tau: must be in (0, 1], got {self.soft_target_tau!r}")


# --------------------------------------------------------------------------------------------- pure pieces


def fit_logistic(x: torch.Tensor, y: torch.Tensor, c: float, max_iter: int = 2000) -> tuple[torch.Tensor, torch.Tensor]:
    """``(w, b)`` minimising ``c * sum log(1 + exp(-y (x w + b))) + |w|^2 / 2`` (scikit-learn's L2 logistic
    regression; ``y`` in ``{-1, +1}``), by L-BFGS in float64."""
    x, y = x.double(), y.double()
    w = torch.zeros(x.shape[-1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS(
        [w, b], lr=1.0, max_iter=max_iter, tolerance_grad=1e-10, tolerance_change=1e-14, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = c * nn.functional.softplus(-y * (x @ w + b)).sum() + 0.5 * w.pow(2).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    return w.detach(), b.detach()


def propensity(logit: torch.Tensor, beta_clip: float, cutoff: float) -> torch.Tensor:
    """``beta = exp(-max(f, -beta_clip))`` (= P(new|x) / P(train|x) for a logit ``f`` of "train"), 0 below
    ``cutoff``."""
    beta = torch.exp(-logit.clamp(min=-beta_clip))
    return torch.where(beta < cutoff, torch.zeros_like(beta), beta)


def effective_sample_size(beta: torch.Tensor) -> float:
    """``(sum beta)^2 / (n * sum beta^2)`` in ``(0, 1]`` (NaN if every weight is 0)."""
    s2 = float(beta.pow(2).sum())
    return float(beta.sum()) ** 2 / (beta.numel() * s2) if s2 > 0 else float("nan")


def proximal_penalty(params: Sequence[torch.Tensor], anchors: Sequence[torch.Tensor], coef: float) -> torch.Tensor:
    """``coef * sum |theta - theta_meta|^2`` over the parameters."""
    return coef * sum(((p - a) ** 2).sum() for p, a in zip(params, anchors, strict=True))  # type: ignore[return-value]


def step_dim(obs_dim: int, action_dim: int) -> int:
    """Size of one history element ``(a, r, s)``."""
    return action_dim + 1 + obs_dim


def episode_windows(
    obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor, starts: torch.Tensor, h: int
) -> torch.Tensor:
    """``[L, (h + 1) * d]`` windows of a sequence of ``L`` transitions: for step ``t``, the ``h`` elements
    ``(a, r, s)`` before it in its episode and its own, oldest first, zero before the episode's start. ``starts``
    ``[L]`` bool marks each episode's first step (the layout of ``Transitions.history``)."""
    el = torch.cat([action, reward.unsqueeze(-1), obs], -1)  # [L, d]
    length, d = el.shape
    ep = torch.cumsum(starts.long(), 0)
    idx = torch.arange(length, device=el.device)
    out = torch.zeros(length, h + 1, d, dtype=el.dtype, device=el.device)
    for i in range(h + 1):  # element i is step t - (h - i)
        src = idx - (h - i)
        ok = (src >= 0) & (ep[src.clamp(min=0)] == ep)
        out[:, i] = torch.where(ok[:, None], el[src.clamp(min=0)], torch.zeros_like(el))
    return out.reshape(length, (h + 1) * d)


class ContextGRU(nn.Module):
    """A one-layer GRU over ``[n, H, d]`` windows; the last hidden state ``[n, hidden]`` is the context feature."""

    def __init__(self, d: int, hidden: int, gen: torch.Generator | None) -> None:
        super().__init__()
        self.d = d
        self.gru = nn.GRU(d, hidden, batch_first=True)
        bound = 1.0 / math.sqrt(hidden)  # torch's own initialisation, drawn from the agent's generator
        with torch.no_grad():
            for p in self.gru.parameters():
                p.copy_(torch.rand(p.shape, generator=gen) * 2 * bound - bound)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        x = window.reshape(*window.shape[:-1], -1, self.d)
        lead = x.shape[:-2]
        _, h = self.gru(x.reshape(-1, *x.shape[-2:]))
        return h[-1].reshape(*lead, -1)


class _Zeros:
    """The empty history window of ``n`` episodes (MQL's belief: its context lives within an episode)."""

    def __init__(self, n: int, dim: int, device: torch.device) -> None:
        self.z = torch.zeros(n, dim, device=device)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.z.clone()

    def observe(self, context: TorchTransitions, valid: torch.Tensor) -> None:
        """Nothing: MQL adapts by gradient steps (:meth:`MQLAgent.adapt`), not by a belief."""

    def current(self) -> _Zeros:
        return self


class MQLAgent(Agent):
    """TD3 actor and twin critic with GRU history contexts, their targets and two Adam optimizers."""

    config_class = MQLConfig
    optimizer_names = ("actor_optim", "critic_optim")
    adapts_at_test_time = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        cfg: MQLConfig,
        device: torch.device,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.d = step_dim(obs_dim, action_dim)
        self.latent_dim = cfg.history_length * self.d
        hidden = [cfg.net_size] * cfg.n_layers
        c = cfg.context_hidden
        self.actor_ctx = ContextGRU(self.d, c, generator)
        self.actor = MLP(obs_dim + c, action_dim, hidden, generator, init="fan_in")
        self.critic_ctx = ContextGRU(self.d, c, generator)
        self.critic = EnsembleMLP(2, obs_dim + action_dim + c, 1, hidden, generator, init="fan_in")
        self.target = nn.ModuleDict(
            {
                "actor_ctx": copy.deepcopy(self.actor_ctx),
                "actor": copy.deepcopy(self.actor),
                "critic_ctx": copy.deepcopy(self.critic_ctx),
                "critic": copy.deepcopy(self.critic),
            }
        )
        self.target.requires_grad_(False)
        self.to(device)
        self.device = device
        self.actor_optim = torch.optim.Adam(self.actor_params(), lr=cfg.lr)
        self.critic_optim = torch.optim.Adam(self.critic_params(), lr=cfg.lr)
        self.total_it = 0
        """TD3 critic steps taken (the policy delay counts them)."""

    def actor_params(self) -> list[nn.Parameter]:
        return [*self.actor_ctx.parameters(), *self.actor.parameters()]

    def critic_params(self) -> list[nn.Parameter]:
        return [*self.critic_ctx.parameters(), *self.critic.parameters()]

    # ------------------------------------------------------------------ the protocol

    def prior(self, n_tasks: int) -> _Zeros:
        return _Zeros(n_tasks, self.latent_dim, self.device)

    def infer(self, context: TorchTransitions) -> _Zeros:
        return _Zeros(context.reward.shape[0], self.latent_dim, self.device)

    def online_belief(self, n: int) -> _Zeros:
        return _Zeros(n, self.latent_dim, self.device)

    def policy_mean(self, obs: torch.Tensor, window: torch.Tensor, target: bool = False) -> torch.Tensor:
        """The deterministic TD3 action ``tanh(actor(s, GRU(window)))``."""
        ctx, actor = (self.target["actor_ctx"], self.target["actor"]) if target else (self.actor_ctx, self.actor)
        return torch.tanh(actor(torch.cat([obs, ctx(window)], -1)))

    def q_values(self, obs: torch.Tensor, action: torch.Tensor, window: torch.Tensor, target: bool = False) -> Any:
        """``[2, N]`` twin Q of ``[N, ...]`` inputs."""
        ctx, critic = (self.target["critic_ctx"], self.target["critic"]) if target else (self.critic_ctx, self.critic)
        return critic(torch.cat([obs, action, ctx(window)], -1)).squeeze(-1)

    def _gauss_log_prob(self, action: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        s = max(self.cfg.expl_noise, 1e-6)
        return (-0.5 * ((action - mean) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def act(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> Action:
        """TD3's behaviour: the actor's action plus ``N(0, expl_noise^2)`` clipped to ``[-1, 1]`` (stored as
        ``tanh(pre_tanh)``); ``log_prob`` is the Gaussian density of the stored action around the actor's."""
        with torch.no_grad():
            mean = self.policy_mean(obs, z)
            if deterministic:
                a = mean
            else:
                noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
                a = (mean + self.cfg.expl_noise * noise).clamp(-1.0, 1.0)
            pre = torch.atanh(a.clamp(-_PRE_TANH_BOUND, _PRE_TANH_BOUND))
            action = torch.tanh(pre)
            lp = torch.zeros(obs.shape[0], device=obs.device) if deterministic else self._gauss_log_prob(action, mean)
            return Action(action, lp, pre)

    def log_prob(self, obs: torch.Tensor, z: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
        return self._gauss_log_prob(torch.tanh(pre_tanh), self.policy_mean(obs, z))

    def advance(self, z: torch.Tensor, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        """Shift the history window: drop the oldest ``(a, r, s)``, append this step's."""
        el = torch.cat([action, reward.unsqueeze(-1), obs], -1)
        return torch.cat([z[:, self.d :], el], -1)

    # ------------------------------------------------------------------ TD3

    def td3_step(
        self,
        tr: TorchTransitions,
        weight: torch.Tensor | None = None,
        anchors: Sequence[torch.Tensor] | None = None,
        prox: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """One TD3 step on flat ``[N, ...]`` transitions with ``history`` ``[N, (H + 1) * d]``.

        ``weight`` ``[N]`` weights the critic's squared errors and the actor's Q term; ``anchors`` (the meta-trained
        actor then critic parameters) add ``prox * |theta - anchor|^2`` to each loss.
        """
        cfg = self.cfg
        if tr.history is None:
            raise ValueError("MQL trains on transitions with their history windows (Transitions.history)")
        hist, nxt_hist = tr.history[:, : -self.d], tr.history[:, self.d :]
        w = torch.ones_like(tr.reward) if weight is None else weight
        with torch.no_grad():
            mean2 = self.policy_mean(tr.next_obs, nxt_hist, target=True)
            noise = torch.randn(mean2.shape, generator=generator, device=mean2.device, dtype=mean2.dtype)
            noise = (noise * cfg.target_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            a2 = (mean2 + noise).clamp(-1.0, 1.0)
            q_next = self.q_values(tr.next_obs, a2, nxt_hist, target=True).min(0).values
            y = tr.reward + (1.0 - tr.terminated) * cfg.discount * q_next
        q = self.q_values(tr.obs, tr.action, hist)
        critic_loss = (w * (q - y).pow(2)).mean(-1).sum()
        n_actor = len(self.actor_params())
        if anchors is not None and prox > 0:
            critic_loss = critic_loss + proximal_penalty(self.critic_params(), anchors[n_actor:], prox)
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optim.step()
        info = {"train/qf_loss": critic_loss.detach(), "train/q_mean": q.detach().mean()}
        self.total_it += 1
        if self.total_it % cfg.policy_delay == 0:
            with torch.no_grad():
                feat = self.critic_ctx(hist)
            a = self.policy_mean(tr.obs, hist)
            q1 = self.critic(torch.cat([tr.obs, a, feat], -1), detach_params=True)[0].squeeze(-1)
            actor_loss = -(w * q1).mean()
            if anchors is not None and prox > 0:
                actor_loss = actor_loss + proximal_penalty(self.actor_params(), anchors[:n_actor], prox)
            self.actor_optim.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_optim.step()
            info["train/policy_loss"] = actor_loss.detach()
            with torch.no_grad():
                for name, mod in (
                    ("actor_ctx", self.actor_ctx),
                    ("actor", self.actor),
                    ("critic_ctx", self.critic_ctx),
                    ("critic", self.critic),
                ):
                    tgt: list[torch.Tensor] = list(self.target[name].parameters())
                    src: list[torch.Tensor] = list(mod.parameters())
                    torch._foreach_lerp_(tgt, src, cfg.soft_target_tau)
        return info

    def update(self, batch: TorchMetaBatch, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One TD3 step on the meta-batch's RL transitions of every task slot together (multi-task TD3)."""
        return self.td3_step(flat(batch.rl), generator=generator)

    # ------------------------------------------------------------------ adaptation

    def features(self, tr: TorchTransitions, ctx: nn.Module) -> torch.Tensor:
        """Classifier features: the context feature of each transition's history (with its observation)."""
        with torch.no_grad():
            assert tr.history is not None
            f = ctx(tr.history[:, : -self.d])
            return torch.cat([f, tr.obs], -1) if self.cfg.enable_beta_obs_cxt else f

    def adapt(
        self,
        context: TorchTransitions,
        valid: torch.Tensor,
        train_data: Callable[[int], Transitions] | None,
        generator: torch.Generator | None = None,
    ) -> dict[str, float]:
        """MQL's adaptation to one task (module docstring); ``train_data(n)`` draws ``[n_train, n]`` meta-training
        transitions with their histories. Without it, only the first phase (on the new data) runs. Gradients are
        enabled here (the evaluation runs under ``torch.no_grad``)."""
        with torch.enable_grad():
            return self._adapt(context, valid, train_data, generator)

    def _adapt(
        self,
        context: TorchTransitions,
        valid: torch.Tensor,
        train_data: Callable[[int], Transitions] | None,
        generator: torch.Generator | None,
    ) -> dict[str, float]:
        cfg = self.cfg
        new = new_task_transitions(context, valid, cfg.history_length)
        # a frozen copy of the meta-trained GRU: the classifier is fitted and applied in one feature space
        meta_ctx = copy.deepcopy(self.actor_ctx if cfg.propensity_context == "actor" else self.critic_ctx)
        anchors = [p.detach().clone() for p in (*self.actor_params(), *self.critic_params())]
        info: dict[str, float] = {"adapt/n_new": float(new.reward.shape[0])}
        lam = cfg.prox_coef
        clf = None
        if train_data is not None:
            n_train_tasks = train_data(1).reward.shape[0]
            per_task = new.reward.shape[0] // n_train_tasks + 2
            old = flat(train_data(per_task).to_torch(self.device))
            x = torch.cat([self.features(new, meta_ctx), self.features(old, meta_ctx)])
            y = torch.cat([-torch.ones(new.reward.shape[0]), torch.ones(old.reward.shape[0])]).to(x.device)
            clf = fit_logistic(x.cpu(), y.cpu(), cfg.lam_csc)
            w, b = (t.to(self.device, torch.float32) for t in clf)
            beta_old = propensity(self.features(old, meta_ctx) @ w + b, cfg.beta_clip, cfg.beta_cutoff)
            ess = effective_sample_size(beta_old)
            info.update({"adapt/ess": ess, "adapt/beta_mean": float(beta_old.mean())})
            if cfg.use_ess_clipping and math.isfinite(ess):
                lam = 1.0 - ess
        info["adapt/prox_coef"] = lam
        for opt in (self.actor_optim, self.critic_optim):
            opt.state.clear()
        for _ in range(cfg.snap_iter_nums):
            self.td3_step(new, generator=generator)
        if train_data is not None and clf is not None:
            n_train_tasks = train_data(1).reward.shape[0]
            per_task = math.ceil(cfg.sample_mult * cfg.adapt_batch_size / n_train_tasks)
            w, b = (t.to(self.device, torch.float32) for t in clf)
            for _ in range(cfg.main_snap_iter_nums):
                batch = flat(train_data(per_task).to_torch(self.device))
                beta = propensity(self.features(batch, meta_ctx) @ w + b, cfg.beta_clip, cfg.beta_cutoff)
                self.td3_step(batch, weight=beta, anchors=anchors, prox=lam, generator=generator)
        return info

    # ------------------------------------------------------------------ state

    def full_state(self) -> dict[str, Any]:
        return {**super().full_state(), "total_it": self.total_it}

    def load_full_state(self, state: dict[str, Any]) -> None:
        super().load_full_state(state)
        self.total_it = int(state["total_it"])


def flat(tr: TorchTransitions) -> TorchTransitions:
    """``[T, B, ...]`` -> ``[T * B, ...]`` (every field that is given)."""
    out = {}
    for name in TorchTransitions.__dataclass_fields__:
        v = getattr(tr, name)
        out[name] = None if v is None else v.reshape(-1, *v.shape[2:])
    return TorchTransitions(**out)  # type: ignore[arg-type]


def new_task_transitions(context: TorchTransitions, valid: torch.Tensor, h: int) -> TorchTransitions:
    """The valid transitions of ``[1, L, ...]`` exploration trajectories with their history windows (an episode
    starts at step 0 and after every terminal or truncated step)."""
    c = flat(context)
    v = valid.reshape(-1).bool()
    ends = (c.terminated + c.truncated).clamp(max=1.0) > 0
    starts = torch.zeros_like(v)
    starts[0] = True
    starts[1:] = ends[:-1]
    hist = episode_windows(c.obs, c.action, c.reward, starts, h)
    out = {name: getattr(c, name) for name in TorchTransitions.__dataclass_fields__}
    out["history"] = hist
    return TorchTransitions(**{k: (None if x is None else x[v]) for k, x in out.items()})  # type: ignore[arg-type]
