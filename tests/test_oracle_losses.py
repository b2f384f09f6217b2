"""Oracle tests of PEARL's losses and target update: every expected value is computed here in plain NumPy from
stub networks whose outputs are closed-form functions of their inputs (no network of the library is evaluated to
build an expectation)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from metarelabel.agents.losses import actor_value_loss, critic_loss, flatten, kl_loss
from metarelabel.agents.networks import PolicyOutput
from metarelabel.agents.pearl import PearlAgent
from metarelabel.agents.posterior import Posterior
from metarelabel.config import AgentConfig
from metarelabel.data.types import TorchMetaBatch, TorchTransitions

OBS, ACT, LAT = 2, 1, 2


class LinearV(nn.Module):
    """``V(s, z) = s_0 + 2 z_0`` on ``[N, obs + latent]`` input; returns ``[N, 1]``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x[:, 0] + 2.0 * x[:, OBS]).unsqueeze(-1)


class TwinQ(nn.Module):
    """``Q_1 = s_0 + a_0 + z_1``, ``Q_2 = s_1 - a_0``; returns ``[2, N, 1]`` (input ``[N, obs + act + latent]``)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[bool] = []

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        self.calls.append(detach_params)
        s0, s1, a0, z1 = x[:, 0], x[:, 1], x[:, OBS], x[:, OBS + ACT + 1]
        return torch.stack([s0 + a0 + z1, s1 - a0]).unsqueeze(-1)


def _numpy_batch(seed: int = 0, t: int = 2, b: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.normal(size=(t, b, OBS)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(t, b, ACT)).astype(np.float32),
        "reward": rng.normal(size=(t, b)).astype(np.float32),
        "next_obs": rng.normal(size=(t, b, OBS)).astype(np.float32),
        # terminal transitions in both tasks, at different positions
        "terminated": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], np.float32)[:t, :b],
        "z": rng.normal(size=(t, LAT)).astype(np.float32),
    }


def _torch(nb: dict[str, np.ndarray], **extra: np.ndarray) -> tuple[TorchTransitions, torch.Tensor]:
    t, b = nb["reward"].shape
    zeros = torch.zeros(t, b)
    tt = TorchTransitions(
        obs=torch.from_numpy(nb["obs"]),
        action=torch.from_numpy(nb["action"]),
        reward=torch.from_numpy(nb["reward"]),
        next_obs=torch.from_numpy(nb["next_obs"]),
        terminated=torch.from_numpy(nb["terminated"]),
        truncated=zeros,
        log_prob=zeros,
        pre_tanh=torch.zeros(t, b, ACT),
        **{k: torch.from_numpy(v) for k, v in extra.items()},
    )
    return tt, torch.from_numpy(nb["z"])


def test_critic_loss_terminal_mask_reward_scale_discount_and_task_latents():
    nb = _numpy_batch()
    cfg = AgentConfig(reward_scale=5.0, discount=0.9)
    batch, z = _torch(nb)
    loss, info = critic_loss(TwinQ(), LinearV(), flatten(batch, z), cfg)

    zz = np.repeat(nb["z"][:, None, :], 3, axis=1)  # each row carries its own task's z
    v_next = nb["next_obs"][..., 0] + 2.0 * zz[..., 0]
    y = 5.0 * nb["reward"] + (1.0 - nb["terminated"]) * 0.9 * v_next
    q1 = nb["obs"][..., 0] + nb["action"][..., 0] + zz[..., 1]
    q2 = nb["obs"][..., 1] - nb["action"][..., 0]
    expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(float(info["train/q_mean"]), (q1.mean() + q2.mean()) / 2, rtol=1e-5, atol=1e-6)
    # the terminal rows' target is the scaled reward alone
    np.testing.assert_allclose(y[nb["terminated"] == 1], 5.0 * nb["reward"][nb["terminated"] == 1])


def test_critic_loss_weight_and_bootstrap_in_numpy():
    nb = _numpy_batch(1)
    cfg = AgentConfig(reward_scale=2.0, discount=0.8)
    w = np.array([[1.0, 3.0, 0.5], [0.0, 2.0, 1.0]], np.float32)
    boot = np.array([[np.nan, 4.0, -2.0], [1.5, np.nan, np.nan]], np.float32)
    batch, z = _torch(nb, weight=w, bootstrap=boot)
    loss, info = critic_loss(TwinQ(), LinearV(), flatten(batch, z), cfg)
    zz = np.repeat(nb["z"][:, None, :], 3, axis=1)
    v_next = np.where(np.isfinite(boot), boot, nb["next_obs"][..., 0] + 2.0 * zz[..., 0])
    y = 2.0 * nb["reward"] + (1.0 - nb["terminated"]) * 0.8 * v_next
    q1 = nb["obs"][..., 0] + nb["action"][..., 0] + zz[..., 1]
    q2 = nb["obs"][..., 1] - nb["action"][..., 0]
    expected = (w * (q1 - y) ** 2).mean() + (w * (q2 - y) ** 2).mean()  # not normalised by sum(w)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(float(info["train/bootstrap_share"]), 0.5)
    np.testing.assert_allclose(float(info["train/weight_mean"]), w.mean(), rtol=1e-6)


def test_critic_target_carries_no_gradient_and_q_does():
    nb = _numpy_batch(2)
    batch, z = _torch(nb)
    z = z.clone().requires_grad_(True)
    loss, _ = critic_loss(TwinQ(), LinearV(), flatten(batch, z), AgentConfig(reward_scale=1.0, discount=0.5))
    loss.backward()
    # d loss / d z_1 comes from Q_1 only (z_1 is not in V): 2 * mean over rows of (q1 - y), per task
    zz = np.repeat(nb["z"][:, None, :], 3, axis=1)
    y = nb["reward"] + (1 - nb["terminated"]) * 0.5 * (nb["next_obs"][..., 0] + 2 * zz[..., 0])
    q1 = nb["obs"][..., 0] + nb["action"][..., 0] + zz[..., 1]
    g1 = 2.0 * (q1 - y).sum(1) / q1.size
    np.testing.assert_allclose(z.grad[:, 1].numpy(), g1, rtol=1e-5, atol=1e-6)
    # z_0 only enters the target V: no gradient through the target
    np.testing.assert_allclose(z.grad[:, 0].numpy(), 0.0)


def test_kl_loss_is_lambda_times_sum_over_tasks():
    rng = np.random.default_rng(3)
    mean = rng.normal(size=(4, 3))
    var = rng.uniform(0.1, 2.0, size=(4, 3))
    kl_np = 0.5 * (var + mean**2 - 1.0 - np.log(var)).sum(-1)  # closed form KL(N(m, v) || N(0, 1)), summed over dims
    post = Posterior(torch.tensor(mean, dtype=torch.float32), torch.tensor(var, dtype=torch.float32))
    np.testing.assert_allclose(post.kl_to_unit().numpy(), kl_np, rtol=1e-5)
    loss, info = kl_loss(post, AgentConfig(kl_lambda=0.7))
    np.testing.assert_allclose(float(loss), 0.7 * kl_np.sum(), rtol=1e-5)  # a sum over tasks, not a mean
    np.testing.assert_allclose(float(info["train/kl_div"]), kl_np.mean(), rtol=1e-5)
    # one dimension by hand: N(1, 2) -> 0.5 * (2 + 1 - 1 - ln 2)
    one = Posterior(torch.tensor([[1.0]]), torch.tensor([[2.0]]))
    np.testing.assert_allclose(float(one.kl_to_unit()), 0.5 * (2.0 - np.log(2.0)), rtol=1e-6)


def _policy_out(seed: int, n: int) -> tuple[PolicyOutput, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    parts = {
        "action": rng.uniform(-1, 1, size=(n, ACT)),
        "log_prob": rng.normal(size=n),
        "mean": rng.normal(size=(n, ACT)),
        "log_std": rng.normal(size=(n, ACT)),
        "pre_tanh": rng.normal(size=(n, 2)),  # two columns so the sum over action dims matters
    }
    parts = {k: v.astype(np.float32) for k, v in parts.items()}
    return PolicyOutput(**{k: torch.from_numpy(v) for k, v in parts.items()}), parts


class ConstV(nn.Module):
    """``V(s, z) = s_1 - z_0``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x[:, 1] - x[:, OBS]).unsqueeze(-1)


def test_actor_value_loss_closed_form():
    n = 6
    rng = np.random.default_rng(4)
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    z = rng.normal(size=(n, LAT)).astype(np.float32)
    out, p = _policy_out(5, n)
    cfg = AgentConfig(policy_mean_reg=0.3, policy_std_reg=0.2, policy_pre_activation_reg=0.1)
    qf = TwinQ()
    loss, info = actor_value_loss(out, qf, ConstV(), torch.from_numpy(obs), torch.from_numpy(z), cfg)

    q1 = obs[:, 0] + p["action"][:, 0] + z[:, 1]
    q2 = obs[:, 1] - p["action"][:, 0]
    min_q = np.minimum(q1, q2)
    v = obs[:, 1] - z[:, 0]
    vf_loss = ((v - (min_q - p["log_prob"])) ** 2).mean()
    pi_loss = (p["log_prob"] - min_q).mean()
    reg = 0.3 * (p["mean"] ** 2).mean() + 0.2 * (p["log_std"] ** 2).mean() + 0.1 * (p["pre_tanh"] ** 2).sum(-1).mean()
    np.testing.assert_allclose(float(loss), vf_loss + pi_loss + reg, rtol=1e-5)
    np.testing.assert_allclose(float(info["train/vf_loss"]), vf_loss, rtol=1e-5)
    np.testing.assert_allclose(float(info["train/policy_loss"]), pi_loss + reg, rtol=1e-5)
    np.testing.assert_allclose(float(info["train/log_pi"]), p["log_prob"].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(info["train/v_mean"]), v.mean(), rtol=1e-5, atol=1e-6)
    assert qf.calls == [True], "the policy's Q term is evaluated with detached Q weights"


def test_value_target_is_detached_and_policy_gradient_flows_through_the_action():
    n = 4
    out, p = _policy_out(6, n)
    action = out.action.clone().requires_grad_(True)
    log_prob = out.log_prob.clone().requires_grad_(True)
    out = PolicyOutput(action, log_prob, out.mean, out.log_std, out.pre_tanh)
    obs = torch.zeros(n, OBS)
    obs[:, 1] = 10.0  # Q_2 = 10 - a > Q_1 = a: the min is Q_1, whose d/da is +1
    z = torch.zeros(n, LAT)
    loss, _ = actor_value_loss(
        out,
        TwinQ(),
        ConstV(),
        obs,
        z,
        AgentConfig(policy_mean_reg=0.0, policy_std_reg=0.0, policy_pre_activation_reg=0.0),
    )
    loss.backward()
    # only pi_loss = mean(log_pi - min_q) reaches a and log_pi (the V target is detached)
    np.testing.assert_allclose(action.grad[:, 0].numpy(), -1.0 / n)
    np.testing.assert_allclose(log_prob.grad.numpy(), 1.0 / n)


def _tiny_agent(**kw) -> PearlAgent:
    cfg = AgentConfig(latent_dim=2, net_size=8, n_layers=1, encoder_hidden=(8,), **kw)
    return PearlAgent(2, 1, cfg, torch.device("cpu"), torch.Generator().manual_seed(0))


def _meta(t: int, b: int, seed: int, act_dim: int = 1, nc: int | None = None) -> TorchMetaBatch:
    """``t`` tasks of ``b`` RL rows and ``nc`` (default ``b``) context rows, ``act_dim`` action dimensions over the
    whole tanh range, about a third of the transitions terminal."""
    g = torch.Generator().manual_seed(seed)

    def tr(n: int) -> TorchTransitions:
        return TorchTransitions(
            obs=torch.randn(t, n, 2, generator=g),
            action=torch.rand(t, n, act_dim, generator=g) * 2 - 1,
            reward=torch.randn(t, n, generator=g),
            next_obs=torch.randn(t, n, 2, generator=g),
            terminated=(torch.rand(t, n, generator=g) < 0.3).float(),
            truncated=torch.zeros(t, n),
            log_prob=torch.zeros(t, n),
            pre_tanh=torch.zeros(t, n, act_dim),
        )

    return TorchMetaBatch(
        torch.arange(t), torch.zeros(t, 2), torch.zeros(t, dtype=torch.bool), tr(b), tr(b if nc is None else nc)
    )


def test_polyak_target_update_moves_by_tau_towards_the_new_value_network():
    tau = 0.1  # not 0.5, where tau and 1 - tau coincide
    agent = _tiny_agent(soft_target_tau=tau)
    with torch.no_grad():  # make target and online V differ before the step
        for p in agent.target_vf.parameters():
            p.add_(0.5)
    old_target = [p.detach().numpy().copy() for p in agent.target_vf.parameters()]
    agent.update(_meta(2, 8, 0), torch.Generator().manual_seed(0))
    for tgt, old, v in zip(agent.target_vf.parameters(), old_target, agent.vf.parameters(), strict=True):
        np.testing.assert_allclose(
            tgt.detach().numpy(), (1 - tau) * old + tau * v.detach().numpy(), rtol=1e-5, atol=1e-6
        )


def test_update_diagnostics_report_the_kl_of_the_context_posterior():
    """The KL enters the update only with the information bottleneck, and it is the KL of q(z | context)."""
    agent = _tiny_agent(kl_lambda=0.5)
    meta = _meta(3, 8, 1)
    with torch.no_grad():
        post = agent.infer(meta.context)
    mean, var = post.mean.numpy(), post.var.numpy()
    kl = 0.5 * (var + mean**2 - 1 - np.log(var)).sum(-1)
    info = agent.update(meta, torch.Generator().manual_seed(0))
    np.testing.assert_allclose(float(info["train/kl_div"]), kl.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(info["train/z_var"]), var.mean(), rtol=1e-5)
    no_ib = _tiny_agent(use_information_bottleneck=False)
    assert "train/kl_div" not in no_ib.update(meta, torch.Generator().manual_seed(0))


def test_encoder_gradient_of_the_kl_term_is_lambda_times_the_summed_closed_form(monkeypatch):
    """With the critic loss zeroed, the encoder's gradient at the critic step is that of
    ``kl_lambda * sum_tasks KL``, the KL written out here from its closed form."""
    import copy

    import metarelabel.agents.pearl as pearl_mod

    agent = _tiny_agent(kl_lambda=0.5)
    twin = copy.deepcopy(agent)
    meta = _meta(3, 8, 2)
    real_critic = pearl_mod.critic_loss
    monkeypatch.setattr(pearl_mod, "critic_loss", lambda *a: (real_critic(*a)[0] * 0.0, real_critic(*a)[1]))
    seen: dict[str, list[torch.Tensor]] = {}
    orig_step = agent.critic_optim.step

    def record(*a, **k):
        seen["g"] = [p.grad.clone() for p in agent.encoder.parameters()]
        return orig_step(*a, **k)

    monkeypatch.setattr(agent.critic_optim, "step", record)
    agent.update(meta, torch.Generator().manual_seed(0))
    post = twin.infer(meta.context)
    kl = 0.5 * (post.var + post.mean.pow(2) - 1.0 - post.var.log()).sum()
    expected = torch.autograd.grad(0.5 * kl, list(twin.encoder.parameters()))
    for g, e in zip(seen["g"], expected, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-7)
