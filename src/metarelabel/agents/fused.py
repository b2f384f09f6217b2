"""``agent.fused``: PEARL's gradient step with hand-written backward passes, no autograd; ``agent.compile``: the
same step as one ``torch.compile`` graph (docs/performance.md).

The same arithmetic as :meth:`PearlAgent._update <metarelabel.agents.pearl.PearlAgent._update>` (the losses of
``agents/losses.py``, the same random draws in the same order, the same two Adam steps and target update), with the
gradients of every network, the posterior and the tanh-Gaussian written out: :func:`critic_grads` and
:func:`actor_grads`, the two halves around the critic's Adam step. They take the networks as tensors
(:class:`Weights`) and the settings as numbers (:class:`Consts`), never the agent, so that under ``agent.compile``
one compiled graph serves every agent of the same shapes (several runs in one process, a resumed run).
``agent.compile`` compiles :func:`whole_step`: both halves, both Adam steps (torch's formula in foreach ops, since
its fused kernel cannot run inside a graph) and the target update, with inductor fusing the elementwise work of
the hand-written backward passes into a few loops. ``tests/test_fused.py`` and ``tests/test_compile.py`` check both
against the plain path (diagnostics, parameters and Adam moments over several steps, to float tolerance).

Supported: the information bottleneck, fp32, and batches without per-row ``weight`` or ``bootstrap`` (a batch with
either goes through the plain path).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch.utils._python_dispatch import _get_current_dispatch_mode

from metarelabel.agents.adam import adam_step, direct_calls
from metarelabel.agents.networks import LOG_STD_MAX, LOG_STD_MIN, MLP
from metarelabel.agents.posterior import MIN_VAR
from metarelabel.data.types import TorchTransitions, context_tensor

if TYPE_CHECKING:
    from metarelabel.agents.pearl import PearlAgent

_LOG_2PI_HALF = 0.5 * math.log(2 * math.pi)

Layers = list[tuple[torch.Tensor, torch.Tensor]]
"""A network as its ``(weight, bias)`` pairs, input layer first (``nn.Linear``'s ``[out, in]`` weights, or an
ensemble's ``[E, in, out]`` and ``[E, 1, out]``). The two halves of the step take tensors only, so that one
compiled graph serves every agent of the same shapes."""


class Weights(NamedTuple):
    """The agent's networks as :data:`Layers` (views of its parameters, not copies)."""

    encoder: Layers
    policy_trunk: Layers
    policy_mean: tuple[torch.Tensor, torch.Tensor]
    policy_log_std: tuple[torch.Tensor, torch.Tensor]
    qf: Layers
    vf: Layers
    target_vf: Layers

    @classmethod
    def of(cls, agent: PearlAgent) -> Weights:
        pol = agent.policy
        return cls(
            encoder=_mlp_layers(agent.encoder),
            policy_trunk=[(lin.weight, lin.bias) for lin in pol.net.hidden],
            policy_mean=(pol.net.out.weight, pol.net.out.bias),
            policy_log_std=(pol.log_std_head.weight, pol.log_std_head.bias),
            qf=list(zip(agent.qf.weights, agent.qf.biases, strict=True)),
            vf=_mlp_layers(agent.vf),
            target_vf=_mlp_layers(agent.target_vf),
        )


class Consts(NamedTuple):
    """The step's settings (``agent.cfg`` and the action size)."""

    latent_dim: int
    action_dim: int
    reward_scale: float
    discount: float
    kl_lambda: float
    policy_mean_reg: float
    policy_std_reg: float
    policy_pre_activation_reg: float

    @classmethod
    def of(cls, agent: PearlAgent) -> Consts:
        c = agent.cfg
        return cls(
            c.latent_dim,
            agent.action_dim,
            float(c.reward_scale),
            float(c.discount),
            float(c.kl_lambda),
            float(c.policy_mean_reg),
            float(c.policy_std_reg),
            float(c.policy_pre_activation_reg),
        )


def _mlp_layers(net: MLP) -> Layers:
    return [(lin.weight, lin.bias) for lin in [*net.hidden, net.out]]


def _mlp_forward(layers: Layers, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Output ``[N, out]`` (ReLU between layers) and the input of every layer (for the backward pass)."""
    inputs = [x]
    h = x
    for w, b in layers[:-1]:
        h = torch.addmm(b, h, w.t()).relu_()
        inputs.append(h)
    w, b = layers[-1]
    return torch.addmm(b, h, w.t()), inputs


def _mlp_backward(layers: Layers, inputs: list[torch.Tensor], g: torch.Tensor) -> Layers:
    """Weight and bias gradients of every layer (in layer order) for output gradient ``g`` (no input gradient)."""
    grads: Layers = []
    for i in range(len(layers) - 1, -1, -1):
        w = layers[i][0]
        grads.append((g.t().mm(inputs[i]), g.sum(0)))
        if i > 0:
            g = torch.ops.aten.threshold_backward(g.mm(w), inputs[i], 0)
    return grads[::-1]


def _ensemble_forward(layers: Layers, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Output ``[E, N]`` (one output unit) and the input of every layer."""
    h = x.unsqueeze(0).expand(layers[0][0].shape[0], *x.shape)
    inputs = [h]
    n = len(layers)
    for i, (w, b) in enumerate(layers):
        h = torch.baddbmm(b, h, w)
        if i < n - 1:
            h = h.relu_()
            inputs.append(h)
    return h.squeeze(-1), inputs


def _ensemble_backward(
    layers: Layers, inputs: list[torch.Tensor], g: torch.Tensor, weight_grads: bool
) -> tuple[torch.Tensor, Layers]:
    """Gradient of the input ``[N, in]`` for output gradient ``g`` ``[E, N]``, and the weight gradients in layer
    order (none if not ``weight_grads``: the policy loss's detached Q)."""
    g = g.unsqueeze(-1)
    grads: Layers = []
    for i in range(len(layers) - 1, -1, -1):
        w = layers[i][0]
        if weight_grads:
            grads.append((torch.bmm(inputs[i].transpose(1, 2), g), g.sum(1, keepdim=True)))
        g = torch.bmm(g, w.transpose(1, 2))
        if i > 0:
            g = torch.ops.aten.threshold_backward(g, inputs[i], 0)
    return g.sum(0), grads[::-1]


def _step(optim: torch.optim.Optimizer, pairs: list[tuple[Layers, Layers]]) -> None:
    """Adam step of ``optim`` with the gradient of every ``(layers, grads)`` pair's parameters."""
    grads = {id(p): g for layers, gl in pairs for p, g in zip(_flat(layers), _flat(gl), strict=True)}
    for group in optim.param_groups:
        for p in group["params"]:
            p.grad = grads[id(p)]
    adam_step(optim)


def fused_update(
    agent: PearlAgent,
    rl: TorchTransitions,
    ctx: TorchTransitions,
    generator: torch.Generator | None,
    compiled: bool = False,
) -> dict[str, torch.Tensor]:
    """One gradient step, equal to ``agent._update(rl, ctx, generator)`` to float tolerance (see the module).

    ``compiled`` (``agent.compile``): the step after the noise draws, both halves, both Adam steps and the target
    update, is one graph through ``torch.compile`` (:func:`whole_step`). A step before the optimizers have state
    (the first one) runs eagerly, as ``torch.optim.Adam`` creates the state, and so does a step under a torch
    dispatch mode (``torch.utils.flop_counter.FlopCounterMode`` in the bench), which torch.compile cannot trace.
    """
    with torch.no_grad():
        eps_z, eps_a = agent.update_noise(rl, generator)  # the plain step's two draws, in its order
        c = context_tensor(ctx, agent.cfg.use_next_obs_in_context)
        w, k = Weights.of(agent), Consts.of(agent)
        data = (c, rl.obs, rl.action, rl.next_obs, rl.reward, rl.terminated, eps_z, eps_a)
        pol_layers = [*w.policy_trunk, w.policy_mean, w.policy_log_std]
        if compiled and _get_current_dispatch_mode() is None:  # a dispatch mode (FLOP counting) runs eagerly
            critic_adam = adam_groups(agent.critic_optim, [w.encoder, w.qf])
            actor_adam = adam_groups(agent.actor_optim, [w.vf, pol_layers])
            if critic_adam is not None and actor_adam is not None:
                torch._foreach_add_(critic_adam[1] + actor_adam[1], 1)
                tau = float(agent.cfg.soft_target_tau)
                return _compiled_step()(w, k, critic_adam[0], actor_adam[0], tau, *data)
        enc_g, qf_g, saved, info, tail = critic_grads(w, k, *data)
        _step(agent.critic_optim, [(w.encoder, enc_g), (w.qf, qf_g)])
        vf_g, pol_g, actor_info = actor_grads(w, k, *saved)
        _step(agent.actor_optim, [(w.vf, vf_g), (pol_layers, pol_g)])
        torch._foreach_lerp_(_flat(w.target_vf), _flat(w.vf), agent.cfg.soft_target_tau)
        return {**info, **actor_info, **tail}


def check_compile(device: torch.device) -> None:
    """Raise :class:`~metarelabel.config.schema.ConfigError` where ``agent.compile`` cannot work on ``device``: on a
    CPU, inductor compiles C++ and needs a compiler (``CXX`` or ``g++`` on the path); on a GPU it writes triton
    kernels and needs triton."""
    from metarelabel.config.schema import ConfigError

    if device.type == "cpu":
        from torch._inductor.cpp_builder import get_cpp_compiler

        try:
            get_cpp_compiler()
        except Exception as e:  # inductor's own error type differs between torch releases
            raise ConfigError(
                "agent.compile: torch.compile on the CPU needs a C++ compiler and none was found "
                f"({type(e).__name__}: {e}); install g++ (Debian: apt install g++) or set CXX, "
                "or set agent.compile=false"
            ) from e
    elif device.type == "cuda":
        try:
            import triton  # noqa: F401
        except ImportError as e:
            raise ConfigError(
                "agent.compile: torch.compile on a GPU needs triton, which is not installed "
                "(pip install triton, matching the torch build), or set agent.compile=false"
            ) from e


_COMPILED_STEP = None


def _compiled_step():
    """:func:`whole_step` under ``torch.compile`` (inductor, static shapes, one graph), built once per process. It
    takes tensors and numbers only, so every agent of the same shapes and settings shares the compiled graph."""
    global _COMPILED_STEP
    if _COMPILED_STEP is None:
        _COMPILED_STEP = torch.compile(whole_step, fullgraph=True, dynamic=False)
    return _COMPILED_STEP


def critic_grads(
    w: Weights,
    k: Consts,
    c: torch.Tensor,
    obs3: torch.Tensor,
    action3: torch.Tensor,
    next_obs3: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor,
    eps_z: torch.Tensor,
    eps_a: torch.Tensor,
) -> tuple[Layers, Layers, tuple, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The critic half: encoder, posterior and twin-Q losses, the gradients of the encoder's and the twin Q's
    layers, the policy sample the actor half needs, and the diagnostics (the critic's, then the posterior's, which
    the step reports last as the plain path does). Reads the weights; changes nothing."""
    lat = k.latent_dim
    t, b = reward.shape
    n = t * b

    # ---------------------------------------------------------------- critic forward: encoder, posterior, z
    nc = c.shape[1]
    enc_out, enc_in = _mlp_forward(w.encoder, c.reshape(t * nc, -1))
    mu = enc_out[:, :lat].reshape(t, nc, lat)
    s = enc_out[:, lat:]
    sp = torch.nn.functional.softplus(s)
    var = sp.clamp_min(MIN_VAR).reshape(t, nc, lat)
    prec = var.reciprocal()
    post_var = prec.sum(1).reciprocal()
    ssum = (mu * prec).sum(1)
    post_mean = post_var * ssum
    sd = post_var.sqrt()
    z = post_mean + sd * eps_z
    zz = z.unsqueeze(1).expand(t, b, lat).reshape(n, lat)
    obs = obs3.reshape(n, -1)

    # policy sample (the same draw as TanhGaussianPolicy.forward, before the critic step as in the plain path)
    xp = torch.cat([obs, zz], -1)
    h_pol = xp
    pol_in = [xp]
    for wt, bs in w.policy_trunk:
        h_pol = torch.addmm(bs, h_pol, wt.t()).relu_()
        pol_in.append(h_pol)
    mean = torch.addmm(w.policy_mean[1], h_pol, w.policy_mean[0].t())
    ls_raw = torch.addmm(w.policy_log_std[1], h_pol, w.policy_log_std[0].t())
    log_std = ls_raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
    std = log_std.exp()
    pre = mean + std * eps_a
    act = torch.tanh(pre)
    u = (pre - mean) / std
    a2 = act.pow(2)
    log_prob = (-0.5 * u.pow(2) - log_std - _LOG_2PI_HALF - torch.log1p(1e-6 - a2)).sum(-1)

    # twin Q and its target
    v_next, _ = _mlp_forward(w.target_vf, torch.cat([next_obs3.reshape(n, -1), zz], -1))
    not_done = 1.0 - terminated.reshape(n)
    y = k.reward_scale * reward.reshape(n) + not_done * k.discount * v_next.squeeze(-1)
    q, q_in = _ensemble_forward(w.qf, torch.cat([obs, action3.reshape(n, -1), zz], -1))
    err = q - y
    qf_loss = err.pow(2).mean(-1).sum()
    kl = 0.5 * (post_var + post_mean.pow(2) - 1.0 - post_var.log()).sum(-1)
    info = {
        "train/qf_loss": qf_loss,
        "train/q_mean": q.mean(),
        "train/kl_div": kl.mean(),
    }
    tail = {"train/z_mean": post_mean.abs().mean(), "train/z_var": post_var.mean()}

    # ---------------------------------------------------------------- critic backward
    dx, qf_grads = _ensemble_backward(w.qf, q_in, err * (2.0 / n), True)
    dz = dx[:, -lat:].reshape(t, b, lat).sum(1)
    lam = k.kl_lambda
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
    enc_grads = _mlp_backward(w.encoder, enc_in, d_enc)
    saved = (obs, act, zz, xp, h_pol, pol_in, mean, ls_raw, log_std, std, pre, u, a2, log_prob, eps_a)
    return enc_grads, qf_grads, saved, info, tail


def actor_grads(
    w: Weights,
    k: Consts,
    obs: torch.Tensor,
    act: torch.Tensor,
    zz: torch.Tensor,
    xp: torch.Tensor,
    h_pol: torch.Tensor,
    pol_in: list[torch.Tensor],
    mean: torch.Tensor,
    ls_raw: torch.Tensor,
    log_std: torch.Tensor,
    std: torch.Tensor,
    pre: torch.Tensor,
    u: torch.Tensor,
    a2: torch.Tensor,
    log_prob: torch.Tensor,
    eps_a: torch.Tensor,
) -> tuple[Layers, Layers, dict[str, torch.Tensor]]:
    """The actor half, against the freshly updated Q: V and policy losses, the gradients of V's layers and of the
    policy's (trunk, mean head, log-std head), and the diagnostics. Reads the weights; changes nothing."""
    n, n_act = obs.shape[0], k.action_dim
    d_obs = obs.shape[1]
    q_new, qn_in = _ensemble_forward(w.qf, torch.cat([obs, act, zz], -1))
    min_q, idx = q_new.min(0)
    v_pred, v_in = _mlp_forward(w.vf, xp)
    v_pred = v_pred.squeeze(-1)
    v_target = min_q - log_prob
    vf_loss = (v_pred - v_target).pow(2).mean()
    pi_loss = (log_prob - min_q).mean()
    na = n * n_act
    reg = (
        k.policy_mean_reg * mean.pow(2).mean()
        + k.policy_std_reg * log_std.pow(2).mean()
        + k.policy_pre_activation_reg * pre.pow(2).sum(-1).mean()
    )
    info = {
        "train/vf_loss": vf_loss,
        "train/policy_loss": pi_loss + reg,
        "train/log_pi": log_prob.mean(),
        "train/v_mean": v_pred.mean(),
    }

    # ---------------------------------------------------------------- actor backward
    vf_grads = _mlp_backward(w.vf, v_in, ((v_pred - v_target) * (2.0 / n)).unsqueeze(-1))
    d_qn = torch.zeros_like(q_new).scatter_(0, idx.unsqueeze(0), torch.full_like(min_q, -1.0 / n).unsqueeze(0))
    d_act = _ensemble_backward(w.qf, qn_in, d_qn, False)[0][:, d_obs : d_obs + n_act]
    dlp = 1.0 / n
    du = -u * dlp
    d_act = d_act + dlp * 2.0 * act / (1.0 + (1e-6 - a2))
    d_pre = du / std + d_act * (1.0 - a2) + k.policy_pre_activation_reg * 2.0 / n * pre
    d_mu_pol = -du / std + d_pre + k.policy_mean_reg * 2.0 / na * mean
    d_std = -du * u / std + d_pre * eps_a
    d_ls = (-dlp + d_std * std + k.policy_std_reg * 2.0 / na * log_std) * (
        (ls_raw >= LOG_STD_MIN) & (ls_raw <= LOG_STD_MAX)
    )
    (head_w, _), (ls_w, _) = w.policy_mean, w.policy_log_std
    pol_grads: Layers = []
    trunk = w.policy_trunk
    if trunk:
        g = torch.addmm(d_mu_pol.mm(head_w), d_ls, ls_w)
        g = torch.ops.aten.threshold_backward(g, h_pol, 0)
        for i in range(len(trunk) - 1, -1, -1):
            pol_grads.append((g.t().mm(pol_in[i]), g.sum(0)))
            if i > 0:
                g = torch.ops.aten.threshold_backward(g.mm(trunk[i][0]), pol_in[i], 0)
    pol_grads = pol_grads[::-1]
    pol_grads.append((d_mu_pol.t().mm(h_pol), d_mu_pol.sum(0)))
    pol_grads.append((d_ls.t().mm(h_pol), d_ls.sum(0)))
    return vf_grads, pol_grads, info


# ---------------------------------------------------------------------------- the whole step as one graph


class AdamGroup(NamedTuple):
    """One parameter group of a fused Adam: its tensors (parameters and state, in the group's order), where each
    parameter's gradient sits in the flattened gradients of the step's half, and the group's settings."""

    params: list[torch.Tensor]
    exp_avgs: list[torch.Tensor]
    exp_avg_sqs: list[torch.Tensor]
    step: torch.Tensor
    grad_index: tuple[int, ...]
    lr: float
    beta1: float
    beta2: float
    weight_decay: float
    eps: float


def adam_groups(
    optim: torch.optim.Optimizer, layers: list[Layers]
) -> tuple[list[AdamGroup], list[torch.Tensor]] | None:
    """``optim``'s groups as :class:`AdamGroup` with gradient positions in the flattened ``layers``, and every step
    count of the optimizer (for the caller to advance by one before the graph runs); None where the direct kernel
    call is not provably ``optim.step()`` (agents/adam.py), e.g. before the first step. Every parameter of a group
    has stepped as often as the others (the agent's optimizers always step all of theirs), so the group's first
    count stands for all of them in the graph."""
    calls = direct_calls(optim, need_grads=False)
    if calls is None:
        return None
    pos = {id(p): i for i, p in enumerate(_flat(*layers))}
    groups, counts = [], []
    for group, params, _grads, avgs, sqs, steps in calls:
        beta1, beta2 = group["betas"]
        counts += steps
        groups.append(
            AdamGroup(
                params,
                avgs,
                sqs,
                steps[0],
                tuple(pos[id(p)] for p in params),
                float(group["lr"]),
                float(beta1),
                float(beta2),
                float(group["weight_decay"]),
                float(group["eps"]),
            )
        )
    return groups, counts


def _adam(groups: list[AdamGroup], flat_grads: list[torch.Tensor]) -> None:
    """Adam's update (torch's formula, not its fused kernel: equal to float rounding), in place, on step counts
    already advanced for this step."""
    for g in groups:
        grads = [flat_grads[i] for i in g.grad_index]
        if g.weight_decay != 0:
            grads = torch._foreach_add(grads, g.params, alpha=g.weight_decay)
        torch._foreach_lerp_(g.exp_avgs, grads, 1 - g.beta1)
        torch._foreach_mul_(g.exp_avg_sqs, g.beta2)
        torch._foreach_addcmul_(g.exp_avg_sqs, grads, grads, value=1 - g.beta2)
        step_size = g.lr / (1 - g.beta1**g.step)
        bias2_sqrt = (1 - g.beta2**g.step).sqrt()
        denom = torch._foreach_add(torch._foreach_div(torch._foreach_sqrt(g.exp_avg_sqs), bias2_sqrt), g.eps)
        torch._foreach_sub_(g.params, torch._foreach_mul(torch._foreach_div(g.exp_avgs, denom), step_size))


def _flat(*layer_lists: Layers) -> list[torch.Tensor]:
    return [t for ls in layer_lists for pair in ls for t in pair]


def whole_step(
    w: Weights,
    k: Consts,
    critic_adam: list[AdamGroup],
    actor_adam: list[AdamGroup],
    tau: float,
    c: torch.Tensor,
    obs3: torch.Tensor,
    action3: torch.Tensor,
    next_obs3: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor,
    eps_z: torch.Tensor,
    eps_a: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Both halves, both Adam steps and the target update (in place), as one function to compile."""
    enc_g, qf_g, saved, info, tail = critic_grads(w, k, c, obs3, action3, next_obs3, reward, terminated, eps_z, eps_a)
    _adam(critic_adam, _flat(enc_g, qf_g))
    vf_g, pol_g, actor_info = actor_grads(w, k, *saved)
    _adam(actor_adam, _flat(vf_g, pol_g))
    torch._foreach_lerp_(_flat(w.target_vf), _flat(w.vf), tau)
    return {**info, **actor_info, **tail}
