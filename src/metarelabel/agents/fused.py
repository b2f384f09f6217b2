"""``agent.fused``: PEARL's gradient step with hand-written backward passes, no autograd (docs/performance.md).

The same arithmetic as :meth:`PearlAgent._update <metarelabel.agents.pearl.PearlAgent._update>` (the losses of
``agents/losses.py``, the same random draws in the same order, the same two Adam steps and target update), with the
gradients of every network, the posterior and the tanh-Gaussian written out. It only exists to measure whether
fewer, larger operations make the small-network step faster; ``tests/test_fused.py`` checks it against the plain
path (losses and updated parameters of one step, to float tolerance).

Supported: the information bottleneck, fp32, and batches without per-row ``weight`` or ``bootstrap`` (a batch with
either goes through the plain path).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn

from metarelabel.agents.networks import LOG_STD_MAX, LOG_STD_MIN, MLP, EnsembleMLP
from metarelabel.agents.posterior import MIN_VAR
from metarelabel.data.types import TorchTransitions, context_tensor

if TYPE_CHECKING:
    from metarelabel.agents.pearl import PearlAgent

_LOG_2PI_HALF = 0.5 * math.log(2 * math.pi)


def _mlp_forward(net: MLP, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Output ``[N, out]`` and the input of every layer (for the backward pass)."""
    inputs = [x]
    h = x
    for lin in net.hidden:
        h = torch.addmm(lin.bias, h, lin.weight.t()).relu_()
        inputs.append(h)
    return torch.addmm(net.out.bias, h, net.out.weight.t()), inputs


def _mlp_backward(
    net: MLP, inputs: list[torch.Tensor], g: torch.Tensor, grads: dict[nn.Parameter, torch.Tensor]
) -> None:
    """Weight and bias gradients of ``net`` for output gradient ``g`` (no input gradient)."""
    layers = [*net.hidden, net.out]
    for i in range(len(layers) - 1, -1, -1):
        lin = layers[i]
        grads[lin.weight] = g.t().mm(inputs[i])
        grads[lin.bias] = g.sum(0)
        if i > 0:
            g = torch.ops.aten.threshold_backward(g.mm(lin.weight), inputs[i], 0)


def _ensemble_forward(net: EnsembleMLP, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Output ``[E, N]`` (one output unit) and the input of every layer."""
    h = x.unsqueeze(0).expand(net.n_members, *x.shape)
    inputs = [h]
    n = len(net.weights)
    for i in range(n):
        h = torch.baddbmm(net.biases[i], h, net.weights[i])
        if i < n - 1:
            h = h.relu_()
            inputs.append(h)
    return h.squeeze(-1), inputs


def _ensemble_backward(
    net: EnsembleMLP,
    inputs: list[torch.Tensor],
    g: torch.Tensor,
    grads: dict[nn.Parameter, torch.Tensor] | None,
) -> torch.Tensor:
    """Gradient of the input ``[N, in]`` for output gradient ``g`` ``[E, N]``; weight gradients into ``grads``
    unless it is None (the policy loss's detached Q weights)."""
    g = g.unsqueeze(-1)
    for i in range(len(net.weights) - 1, -1, -1):
        w = net.weights[i]
        if grads is not None:
            grads[w] = torch.bmm(inputs[i].transpose(1, 2), g)
            grads[net.biases[i]] = g.sum(1, keepdim=True)
        g = torch.bmm(g, w.transpose(1, 2))
        if i > 0:
            g = torch.ops.aten.threshold_backward(g, inputs[i], 0)
    return g.sum(0)


def _step(optim: torch.optim.Optimizer, grads: dict[nn.Parameter, torch.Tensor]) -> None:
    for group in optim.param_groups:
        for p in group["params"]:
            p.grad = grads[p]
    optim.step()


def fused_update(
    agent: PearlAgent, rl: TorchTransitions, ctx: TorchTransitions, generator: torch.Generator | None
) -> dict[str, torch.Tensor]:
    """One gradient step, equal to ``agent._update(rl, ctx, generator)`` to float tolerance (see the module)."""
    with torch.no_grad():
        cfg = agent.cfg
        lat, n_act = cfg.latent_dim, agent.action_dim
        t, b = rl.reward.shape
        n = t * b

        # ---------------------------------------------------------------- critic forward: encoder, posterior, z
        c = context_tensor(ctx, cfg.use_next_obs_in_context)
        nc = c.shape[1]
        enc_out, enc_in = _mlp_forward(agent.encoder, c.reshape(t * nc, -1))
        mu = enc_out[:, :lat].reshape(t, nc, lat)
        s = enc_out[:, lat:]
        sp = torch.nn.functional.softplus(s)
        var = sp.clamp_min(MIN_VAR).reshape(t, nc, lat)
        prec = var.reciprocal()
        post_var = prec.sum(1).reciprocal()
        ssum = (mu * prec).sum(1)
        post_mean = post_var * ssum
        eps_z = torch.randn(post_mean.shape, generator=generator, device=post_mean.device, dtype=post_mean.dtype)
        sd = post_var.sqrt()
        z = post_mean + sd * eps_z
        zz = z.unsqueeze(1).expand(t, b, lat).reshape(n, lat)
        obs = rl.obs.reshape(n, -1)
        d_obs = obs.shape[1]

        # policy sample (same draw as TanhGaussianPolicy.forward, before the critic step as in the plain path)
        xp = torch.cat([obs, zz], -1)
        h_pol = xp
        pol_in = [xp]
        for lin in agent.policy.net.hidden:
            h_pol = torch.addmm(lin.bias, h_pol, lin.weight.t()).relu_()
            pol_in.append(h_pol)
        mean = torch.addmm(agent.policy.net.out.bias, h_pol, agent.policy.net.out.weight.t())
        ls_raw = torch.addmm(agent.policy.log_std_head.bias, h_pol, agent.policy.log_std_head.weight.t())
        log_std = ls_raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        eps_a = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        pre = mean + std * eps_a
        act = torch.tanh(pre)
        u = (pre - mean) / std
        a2 = act.pow(2)
        log_prob = (-0.5 * u.pow(2) - log_std - _LOG_2PI_HALF - torch.log1p(1e-6 - a2)).sum(-1)

        # twin Q and its target
        v_next, _ = _mlp_forward(agent.target_vf, torch.cat([rl.next_obs.reshape(n, -1), zz], -1))
        not_done = 1.0 - rl.terminated.reshape(n)
        y = cfg.reward_scale * rl.reward.reshape(n) + not_done * cfg.discount * v_next.squeeze(-1)
        q, q_in = _ensemble_forward(agent.qf, torch.cat([obs, rl.action.reshape(n, -1), zz], -1))
        err = q - y
        qf_loss = err.pow(2).mean(-1).sum()
        kl = 0.5 * (post_var + post_mean.pow(2) - 1.0 - post_var.log()).sum(-1)
        info = {"train/qf_loss": qf_loss, "train/q_mean": q.mean(), "train/kl_div": kl.mean()}

        # ---------------------------------------------------------------- critic backward
        grads: dict[nn.Parameter, torch.Tensor] = {}
        dx = _ensemble_backward(agent.qf, q_in, err * (2.0 / n), grads)
        dz = dx[:, -lat:].reshape(t, b, lat).sum(1)
        lam = cfg.kl_lambda
        d_mean = dz + lam * post_mean
        d_var = dz * eps_z * 0.5 / sd + lam * 0.5 * (1.0 - post_var.reciprocal())
        d_var = d_var + d_mean * ssum
        d_s = (d_mean * post_var).unsqueeze(1)  # gradient of the precision-weighted sum
        d_prec_sum = -d_var * post_var.pow(2)
        d_mu = d_s * prec
        d_prec = d_s * mu + d_prec_sum.unsqueeze(1)
        d_v = (-d_prec * prec.pow(2)).reshape(t * nc, lat) * (sp >= MIN_VAR)
        d_sraw = torch.ops.aten.softplus_backward(d_v, s, 1.0, 20.0)
        d_enc = torch.cat([d_mu.reshape(t * nc, lat), d_sraw], -1)
        _mlp_backward(agent.encoder, enc_in, d_enc, grads)
        _step(agent.critic_optim, grads)

        # ---------------------------------------------------------------- actor forward (updated Q)
        q_new, qn_in = _ensemble_forward(agent.qf, torch.cat([obs, act, zz], -1))
        min_q, idx = q_new.min(0)
        v_pred, v_in = _mlp_forward(agent.vf, xp)
        v_pred = v_pred.squeeze(-1)
        v_target = min_q - log_prob
        vf_loss = (v_pred - v_target).pow(2).mean()
        pi_loss = (log_prob - min_q).mean()
        na = n * n_act
        reg = (
            cfg.policy_mean_reg * mean.pow(2).mean()
            + cfg.policy_std_reg * log_std.pow(2).mean()
            + cfg.policy_pre_activation_reg * pre.pow(2).sum(-1).mean()
        )
        info.update(
            {
                "train/vf_loss": vf_loss,
                "train/policy_loss": pi_loss + reg,
                "train/log_pi": log_prob.mean(),
                "train/v_mean": v_pred.mean(),
            }
        )

        # ---------------------------------------------------------------- actor backward
        grads = {}
        _mlp_backward(agent.vf, v_in, ((v_pred - v_target) * (2.0 / n)).unsqueeze(-1), grads)
        d_qn = torch.zeros_like(q_new).scatter_(0, idx.unsqueeze(0), torch.full_like(min_q, -1.0 / n).unsqueeze(0))
        d_act = _ensemble_backward(agent.qf, qn_in, d_qn, None)[:, d_obs : d_obs + n_act]
        dlp = 1.0 / n
        du = -u * dlp
        d_act = d_act + dlp * 2.0 * act / (1.0 + (1e-6 - a2))
        d_pre = du / std + d_act * (1.0 - a2) + cfg.policy_pre_activation_reg * 2.0 / n * pre
        d_mu_pol = -du / std + d_pre + cfg.policy_mean_reg * 2.0 / na * mean
        d_std = -du * u / std + d_pre * eps_a
        d_ls = (-dlp + d_std * std + cfg.policy_std_reg * 2.0 / na * log_std) * (
            (ls_raw >= LOG_STD_MIN) & (ls_raw <= LOG_STD_MAX)
        )
        head, ls_head = agent.policy.net.out, agent.policy.log_std_head
        grads[head.weight] = d_mu_pol.t().mm(h_pol)
        grads[head.bias] = d_mu_pol.sum(0)
        grads[ls_head.weight] = d_ls.t().mm(h_pol)
        grads[ls_head.bias] = d_ls.sum(0)
        hidden = list(agent.policy.net.hidden)
        if hidden:
            g = torch.addmm(d_mu_pol.mm(head.weight), d_ls, ls_head.weight)
            g = torch.ops.aten.threshold_backward(g, h_pol, 0)
            for i in range(len(hidden) - 1, -1, -1):
                grads[hidden[i].weight] = g.t().mm(pol_in[i])
                grads[hidden[i].bias] = g.sum(0)
                if i > 0:
                    g = torch.ops.aten.threshold_backward(g.mm(hidden[i].weight), pol_in[i], 0)
        _step(agent.actor_optim, grads)

        torch._foreach_lerp_(list(agent.target_vf.parameters()), list(agent.vf.parameters()), cfg.soft_target_tau)
        info["train/z_mean"] = post_mean.abs().mean()
        info["train/z_var"] = post_var.mean()
        return info
