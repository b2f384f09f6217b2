"""PEARL (Rakelly et al., 2019): SAC on (s, z) with a probabilistic context encoder.

:class:`PearlAgent` owns the networks and optimizers and nothing else: it keeps no hidden "current task" or
"current z". The posterior is returned by :meth:`PearlAgent.infer_posterior` and passed back in by the caller.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch
from torch import nn

from metarelabel.agents.adam import adam_step
from metarelabel.agents.base import Action, Agent
from metarelabel.agents.losses import actor_value_loss, critic_loss, flatten, kl_loss
from metarelabel.agents.networks import MLP, EnsembleMLP, PolicyOutput, TanhGaussianPolicy
from metarelabel.agents.posterior import OnlinePosterior, Posterior, encode_posterior, prior
from metarelabel.agents.precision import PrecisionChoice, native_bf16, resolve_precision
from metarelabel.config.schema import AgentConfig
from metarelabel.data.types import TorchMetaBatch, TorchTransitions, context_tensor


class PearlAgent(Agent):
    """PEARL's encoder, tanh-Gaussian policy, twin Q, V and target V, with their Adam optimizers.

    The task belief is the posterior ``q(z | c)`` of the encoder (:class:`~metarelabel.agents.posterior.Posterior`).

    Args:
        obs_dim, action_dim: sizes of the family's spaces.
        cfg: network and loss settings.
        device: where every module lives.
        generator: RNG used for the initialisation of every weight.
    """

    config_class = AgentConfig
    optimizer_names = ("critic_optim", "actor_optim")

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        cfg: AgentConfig,
        device: torch.device,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if cfg.compile:
            from metarelabel.agents.fused import check_compile  # agent.compile: fails here, before any work

            check_compile(device)
        self.cfg = cfg
        self.obs_dim, self.action_dim, self.latent_dim = obs_dim, action_dim, cfg.latent_dim
        self.ctx_dim = obs_dim + action_dim + 1 + (obs_dim if cfg.use_next_obs_in_context else 0)
        z = cfg.latent_dim
        hidden = [cfg.net_size] * cfg.n_layers
        enc_out = 2 * z if cfg.use_information_bottleneck else z
        init = cfg.init  # hidden-layer weight bounds: rlkit's 1/sqrt(out) or 1/sqrt(in) (agents/networks.py)
        self.encoder = MLP(self.ctx_dim, enc_out, cfg.encoder_hidden, generator, init=init)
        self.policy = TanhGaussianPolicy(obs_dim + z, action_dim, hidden, generator, init=init)
        self.qf = EnsembleMLP(2, obs_dim + action_dim + z, 1, hidden, generator, init=init)
        self.vf = MLP(obs_dim + z, 1, hidden, generator, init=init)
        self.target_vf = MLP(obs_dim + z, 1, hidden, generator, init=init)
        self.target_vf.load_state_dict(self.vf.state_dict())
        self.target_vf.requires_grad_(False)
        self.to(device)
        self.device = device
        self.precision_choice: PrecisionChoice = resolve_precision(
            cfg.precision, device, obs_dim + z, hidden, native=native_bf16(device)
        )
        """What ``agent.precision`` resolved to (``auto``: agents/precision.py); restored from checkpoints."""
        if self.precision_choice.requested == "bf16" and not native_bf16(device):
            warnings.warn(
                f"agent.precision=bf16: {device.type} has no native bf16 matmul here (no AMX or AVX-512-BF16), "
                "so bf16 is emulated and slower than fp32",
                stacklevel=2,
            )
        # Two Adam optimizers, one per backward pass, each with a parameter group (and learning rate) per network.
        # Per-parameter Adam makes this identical to oyster's four optimizers; the fused kernel is one call.
        self.critic_optim = _adam(
            [(self.encoder, cfg.context_lr), (self.qf, cfg.qf_lr)], fused=device.type in ("cpu", "cuda")
        )
        self.actor_optim = _adam(
            [(self.policy, cfg.policy_lr), (self.vf, cfg.vf_lr)], fused=device.type in ("cpu", "cuda")
        )

    # ------------------------------------------------------------------ inference

    def infer_posterior(self, context: torch.Tensor) -> Posterior:
        """``q(z | c)`` for every task at once.

        Args:
            context: ``[T, N, ctx_dim]`` context transitions (s, a, r[, s']) of each task.
        """
        return encode_posterior(self.encoder(context), self.cfg.latent_dim, self.cfg.use_information_bottleneck)

    def infer(self, context: TorchTransitions) -> Posterior:
        return self.infer_posterior(context_tensor(context, self.cfg.use_next_obs_in_context))

    def prior(self, n_tasks: int) -> Posterior:
        return prior(n_tasks, self.cfg.latent_dim, self.device)

    def online_belief(self, n: int) -> PearlOnlineBelief:
        return PearlOnlineBelief(self, n)

    def act(
        self,
        obs: torch.Tensor,
        z: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> Action:
        """Actions for ``n`` episodes in one forward pass.

        Args:
            obs: ``[n, obs_dim]``.
            z: ``[n, latent]`` latent of each episode's task.

        Returns:
            actions in ``[-1, 1]``, log-probabilities (0 when deterministic) and pre-tanh actions.
        """
        with torch.no_grad():
            out = self.policy(torch.cat([obs, z], -1), deterministic=deterministic, generator=generator)
            lp = torch.zeros_like(out.log_prob) if deterministic else out.log_prob
            return Action(out.action, lp, out.pre_tanh)

    def log_prob(self, obs: torch.Tensor, z: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
        """``[...]`` log pi(tanh(pre_tanh) | s, z) (differentiable; wrap in ``torch.no_grad`` to only read)."""
        return self.policy.log_prob(torch.cat([obs, z], -1), pre_tanh)

    # ------------------------------------------------------------------ training

    def update(self, batch: TorchMetaBatch, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """One PEARL gradient step on a meta-batch.

        Args:
            batch: ``batch.rl`` ``[T, B, ...]`` transitions for the SAC losses (their optional ``weight`` and
                ``bootstrap`` enter the critic loss) and ``batch.context`` ``[T, Nc, ...]`` context transitions of
                the same T tasks, in the same order.
            generator: RNG of the latent and action samples.

        Returns:
            Detached scalar diagnostics.
        """
        if (self.cfg.fused or self.cfg.compile) and batch.rl.weight is None and batch.rl.bootstrap is None:
            from metarelabel.agents.fused import fused_update  # agent.fused: no autograd (agents/fused.py)

            return fused_update(self, batch.rl, batch.context, generator, compiled=self.cfg.compile)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            return self._update(batch.rl, batch.context, generator)

    def _update(
        self, rl_batch: TorchTransitions, ctx_batch: TorchTransitions, generator: torch.Generator | None
    ) -> dict[str, torch.Tensor]:
        eps_z, eps_a = self.update_noise(rl_batch, generator)
        q_loss, info, actor_in = self.critic_part(rl_batch, ctx_batch, eps_z, eps_a)
        self.critic_optim.zero_grad(set_to_none=True)
        q_loss.backward()
        adam_step(self.critic_optim)

        # V and policy, against the freshly updated Q (as the reference)
        av_loss, av_info = self.actor_part(*actor_in)
        self.actor_optim.zero_grad(set_to_none=True)
        av_loss.backward()
        adam_step(self.actor_optim)

        with torch.no_grad():
            torch._foreach_lerp_(
                list(self.target_vf.parameters()), list(self.vf.parameters()), self.cfg.soft_target_tau
            )
        return _ordered_info(info, av_info)

    # The step in two parts, shared by :meth:`update` and the seed-batched update (``agents/seed_batch.py``), which
    # runs them once with S runs' weights stacked (``torch.func.functional_call``) on batches with a leading run
    # dimension: no randomness inside (the noise is drawn first, in the order of the reference's step), and every
    # reduction over trailing dimensions only.

    def update_noise(
        self, rl_batch: TorchTransitions, generator: torch.Generator | None
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """The step's standard-normal noise, drawn from ``generator`` in the step's order: the latent sample
        ``[T, latent]`` (None without the information bottleneck) then the policy's action sample ``[T*B, act]``,
        on the batch's device and in the weights' dtype (not torch's default dtype)."""
        t, b = rl_batch.reward.shape
        like = {"device": rl_batch.reward.device, "dtype": self.encoder.out.weight.dtype}
        eps_z = None
        if self.cfg.use_information_bottleneck:
            eps_z = torch.randn((t, self.latent_dim), generator=generator, **like)
        return eps_z, torch.randn((t * b, self.action_dim), generator=generator, **like)

    def critic_part(
        self,
        rl_batch: TorchTransitions,
        ctx_batch: TorchTransitions,
        eps_z: torch.Tensor | None,
        eps_a: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], tuple[torch.Tensor, ...]]:
        """Encoder + twin-Q loss (KL included) and the inputs of :meth:`actor_part`: the policy's sample on the
        batch (drawn before the critic step, as the reference), the flat observations and the detached latents."""
        cfg = self.cfg
        posterior = self.infer(ctx_batch)
        z = posterior.sample(eps=eps_z)
        fb = flatten(rl_batch, z)
        z_det = fb.z.detach()
        po = self.policy(torch.cat([fb.obs, z_det], -1), eps=eps_a)
        # encoder + twin Q: one backward through the encoder for KL and Q loss together
        q_loss, info = critic_loss(self.qf, self.target_vf, fb, cfg)
        if cfg.use_information_bottleneck:
            k_loss, k_info = kl_loss(posterior, cfg)
            info.update(k_info)
            q_loss = q_loss + k_loss
        info["train/z_mean"] = posterior.mean.detach().abs().mean((-2, -1))
        info["train/z_var"] = posterior.var.detach().mean((-2, -1))
        return q_loss, info, (po.action, po.log_prob, po.mean, po.log_std, po.pre_tanh, fb.obs, z_det)

    def actor_part(
        self,
        action: torch.Tensor,
        log_prob: torch.Tensor,
        mean: torch.Tensor,
        log_std: torch.Tensor,
        pre_tanh: torch.Tensor,
        obs: torch.Tensor,
        z_det: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """V + policy loss against the current twin Q (see :func:`~metarelabel.agents.losses.actor_value_loss`)."""
        po = PolicyOutput(action, log_prob, mean, log_std, pre_tanh)
        return actor_value_loss(po, self.qf, self.vf, obs, z_det, self.cfg)

    @property
    def precision(self) -> str:
        """``fp32`` or ``bf16``: the resolved ``agent.precision`` the gradient step runs in."""
        return self.precision_choice.chosen

    # ------------------------------------------------------------------ state

    def full_state(self) -> dict[str, Any]:
        """Networks, optimizers and the resolved precision, for checkpoints."""
        return {**super().full_state(), "precision": self.precision_choice.to_dict()}

    def load_full_state(self, state: dict[str, Any]) -> None:
        super().load_full_state(state)
        saved = state.get("precision")  # absent in checkpoints of older versions: keep this process's choice
        if saved is not None and saved["requested"] == self.precision_choice.requested:
            # a resumed ``auto`` run keeps the precision it started with (the probe could decide otherwise now)
            self.precision_choice = PrecisionChoice(**saved)


class PearlOnlineBelief:
    """PEARL's posterior over the tasks of ``n`` parallel episodes, grown one trajectory at a time.

    Adding context only adds its factors to a running product (:class:`OnlinePosterior`); the accumulated context is
    never re-encoded.
    """

    def __init__(self, agent: PearlAgent, n: int) -> None:
        self.agent = agent
        cfg = agent.cfg
        self.post = OnlinePosterior(n, cfg.latent_dim, cfg.use_information_bottleneck, agent.device)

    def observe(self, context: TorchTransitions, valid: torch.Tensor) -> None:
        with torch.no_grad():
            ctx = context_tensor(context, self.agent.cfg.use_next_obs_in_context)
            self.post.add(self.agent.encoder(ctx), valid)

    def current(self) -> Posterior:
        return self.post.posterior()


def _ordered_info(critic_info: dict[str, torch.Tensor], actor_info: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The step's diagnostics in the order ``progress.csv`` has always had: critic, actor, then the latent's."""
    tail = {k: critic_info[k] for k in ("train/z_mean", "train/z_var")}
    head = {k: v for k, v in critic_info.items() if k not in tail}
    return {**head, **actor_info, **tail}


def _adam(groups: list[tuple[nn.Module, float]], fused: bool) -> torch.optim.Adam:
    return torch.optim.Adam([{"params": list(m.parameters()), "lr": lr} for m, lr in groups], fused=fused)
