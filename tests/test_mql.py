"""MQL: oracle tests of the propensity classifier, beta, ESS, the proximal term, history windows and rollback."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from metarelabel import apply_overrides, make_config
from metarelabel.agents.mql import (
    effective_sample_size,
    episode_windows,
    fit_logistic,
    flat,
    new_task_transitions,
    propensity,
    proximal_penalty,
)
from metarelabel.collect import rollout
from metarelabel.data.types import TorchTransitions
from metarelabel.relabel.mql_history import history_windows
from metarelabel.train import Trainer
from tests.test_algorithms import tiny_overrides


@pytest.fixture(autouse=True)
def one_thread():
    """The GRU is slower with 2 threads than with 1 on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


FAST_ADAPT = {"agent.snap_iter_nums": "2", "agent.main_snap_iter_nums": "3", "agent.adapt_batch_size": "16"}


def tiny_mql(**extra: str) -> Trainer:
    cfg = apply_overrides(
        make_config("point-robot-far", algo="mql"), {**tiny_overrides("mql"), "device": "cpu", **FAST_ADAPT, **extra}
    )
    return Trainer.create(cfg)


def test_beta_from_a_fitted_classifier_on_separable_data():
    x = np.array([[-2.0, 0.5], [-1.5, -0.3], [-1.0, 0.1], [1.0, 0.0], [1.5, 0.4], [3.0, -0.2]])
    y = np.array([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])  # -1 = new task, +1 = train tasks
    c = 0.5

    def objective(p: np.ndarray) -> float:  # scikit-learn's: C * logistic loss + |w|^2 / 2, intercept free
        f = x @ p[:2] + p[2]
        return c * np.logaddexp(0.0, -y * f).sum() + 0.5 * (p[:2] ** 2).sum()

    ref = minimize(objective, np.zeros(3), method="BFGS", options={"gtol": 1e-10}).x
    w, b = fit_logistic(torch.tensor(x), torch.tensor(y), c)
    np.testing.assert_allclose(w.numpy(), ref[:2], atol=1e-5)
    np.testing.assert_allclose(float(b), ref[2], atol=1e-5)
    f = x @ ref[:2] + ref[2]
    clip, cutoff = 1.0, 0.1
    want = np.exp(-np.maximum(f, -clip))
    want[want < cutoff] = 0.0
    got = propensity(torch.tensor(f), clip, cutoff).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert (got[:3] > 1).all() and (got[3:] < 1).all()  # new-task points weigh more than the train points
    # clipping and the cut-off, on chosen logits
    np.testing.assert_allclose(propensity(torch.tensor([-5.0, 0.0, 3.0]), 1.0, 0.1).numpy(), [np.e, 1.0, 0.0])


def test_effective_sample_size_on_hand_made_weights():
    assert effective_sample_size(torch.tensor([1.0, 1.0, 0.0, 2.0])) == pytest.approx(16 / 24)
    assert effective_sample_size(torch.full((5,), 0.3)) == pytest.approx(1.0)
    assert np.isnan(effective_sample_size(torch.zeros(3)))


def test_proximal_gradient():
    theta = [torch.tensor([1.0, -2.0], requires_grad=True), torch.tensor([[0.5]], requires_grad=True)]
    anchor = [torch.tensor([0.0, 1.0]), torch.tensor([[2.0]])]
    loss = proximal_penalty(theta, anchor, 0.1)
    assert float(loss.detach()) == pytest.approx(0.1 * (1 + 9 + 2.25))
    loss.backward()
    for t, a in zip(theta, anchor, strict=True):
        np.testing.assert_allclose(t.grad.numpy(), 2 * 0.1 * (t.detach() - a).numpy(), rtol=1e-6)


def test_history_windows_match_the_rollout_and_the_episode():
    """The buffer's windows, the windows of one episode sequence and the window the rollout acts with agree."""
    tr = tiny_mql()
    agent, h, d = tr.agent, tr.cfg.agent.history_length, tr.agent.d
    seen: list[torch.Tensor] = []
    real_act = agent.act

    def spy(obs, z, deterministic=False, generator=None):
        seen.append(z.clone())
        return real_act(obs, z, deterministic, generator)

    agent.act = spy  # type: ignore[method-assign]
    eps = rollout(tr.envs.get(2), agent, tr.split.train[:2], agent.prior(2).sample(), 20, tr.act_rng, False, "dense")
    agent.act = real_act  # type: ignore[method-assign]
    tr.rl_buffer.add(np.array([1, 1]), eps)  # two episodes in one task: the second's windows restart
    slots = np.arange(40)[None]
    win = history_windows(tr.rl_buffer, np.array([1]), slots, h, "dense")[0]
    for e in range(2):
        rows = slice(20 * e, 20 * (e + 1))
        for t in (0, 1, 7, 19):
            np.testing.assert_allclose(win[rows][t, :-d], seen[t][e].numpy(), atol=1e-6)  # what the actor read
        starts = torch.zeros(20, dtype=torch.bool)
        starts[0] = True
        own = episode_windows(
            torch.from_numpy(eps.obs[e]),
            torch.from_numpy(eps.action[e]),
            torch.from_numpy(eps.rewards["dense"][e]),
            starts,
            h,
        )
        np.testing.assert_allclose(win[rows], own.numpy(), atol=1e-6)
    # by hand: step 3's window ends with steps 0..3 as (a, r, s) and is zero before them
    el = np.concatenate([eps.action[0], eps.rewards["dense"][0][:, None], eps.obs[0]], -1)
    w3 = win[3].reshape(h + 1, d)
    np.testing.assert_allclose(w3[-4:], el[:4], atol=1e-6)
    assert (w3[:-4] == 0).all()


def test_rollback_restores_every_weight_and_optimizer_state():
    tr = tiny_mql()
    tr.collect_iteration()
    tr.train_steps(4)  # optimizer states exist
    before = copy.deepcopy(tr.agent.full_state())
    changed = []
    real_adapt = tr.agent.adapt

    def spy(*args, **kw):
        out = real_adapt(*args, **kw)
        now = tr.agent.state_dict()
        changed.append(any(not torch.equal(now[k], v) for k, v in before["modules"].items()))
        return out

    tr.agent.adapt = spy  # type: ignore[method-assign]
    tr.evaluate()
    assert changed and all(changed)  # every run adapted its weights ...
    after = tr.agent.full_state()  # ... and every weight and optimizer state is back
    for k, v in before["modules"].items():
        assert torch.equal(after["modules"][k], v), k
    for name in ("actor_optim", "critic_optim"):
        s0, s1 = before[name]["state"], after[name]["state"]
        assert s0.keys() == s1.keys() and s0
        for i in s0:
            for key in s0[i]:
                assert torch.equal(torch.as_tensor(s0[i][key]), torch.as_tensor(s1[i][key])), (name, i, key)
    assert after["total_it"] == before["total_it"]


def test_mql_adaptation_smoke():
    """One adaptation on a test task: the classifier separates, ESS is a share, lambda is prox_coef (or 1 - ESS)."""
    for ess_clip in ("false", "true"):
        tr = tiny_mql(**{"agent.use_ess_clipping": ess_clip})
        tr.collect_iteration()
        tr.train_steps(3)
        eps = rollout(tr.envs.get(1), tr.agent, tr.split.test[:1], tr.agent.prior(1).sample(), 20, tr.act_rng)
        from metarelabel.evaluate import episode_context

        ctx = episode_context(eps, "sparse", tr.device)
        info = tr.agent.adapt(ctx, torch.from_numpy(eps.valid), tr.relabeler.adaptation_data())
        assert info["adapt/n_new"] == 20 and 0 < info["adapt/ess"] <= 1
        want = 1 - info["adapt/ess"] if ess_clip == "true" else 0.1
        assert info["adapt/prox_coef"] == pytest.approx(want)


def test_episode_windows_restart_at_an_episode_start_by_hand():
    """Two episodes in one sequence (the second starts at step 2), h = 2: a window never reaches into the
    previous episode."""
    obs = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    action = torch.tensor([[10.0], [20.0], [30.0], [40.0]])
    reward = torch.tensor([100.0, 200.0, 300.0, 400.0])
    starts = torch.tensor([True, False, True, False])
    el = np.array([[10, 100, 1], [20, 200, 2], [30, 300, 3], [40, 400, 4]], np.float32)  # (a, r, s) per step
    zero = np.zeros(3, np.float32)
    want = np.stack(
        [
            np.concatenate([zero, zero, el[0]]),
            np.concatenate([zero, el[0], el[1]]),
            np.concatenate([zero, zero, el[2]]),
            np.concatenate([zero, el[2], el[3]]),
        ]
    )
    np.testing.assert_array_equal(episode_windows(obs, action, reward, starts, 2).numpy(), want)


def test_td3_critic_loss_is_the_weighted_clipped_double_q_regression():
    """``qf_loss = sum_i mean_n w_n (Q_i - y_n)^2`` with ``y = r + (1 - done) gamma min_i Q'_i(s', a'~)``, the
    target action drawn with the same generator state; recomputed here from the agent's own network outputs."""
    tr = tiny_mql()
    agent, cfg = tr.agent, tr.cfg.agent
    d, h, n = agent.d, cfg.history_length, 6
    with torch.no_grad():  # targets that differ from the online networks
        for mod in agent.target.values():
            for p in mod.parameters():
                p.add_(0.05)
    g = torch.Generator().manual_seed(0)

    def r(*s):
        return torch.randn(*s, generator=g)

    obs_dim, act_dim = tr.family.obs_dim, tr.family.action_dim
    batch = TorchTransitions(
        r(n, obs_dim), r(n, act_dim).tanh(), r(n), r(n, obs_dim), torch.tensor([0.0, 1.0, 0.0, 1.0, 0.0, 0.0]),
        torch.zeros(n), torch.zeros(n), r(n, act_dim), history=r(n, (h + 2) * d),
    )  # fmt: skip
    w = torch.tensor([0.1, 2.0, 0.5, 1.0, 3.0, 0.0])
    with torch.no_grad():
        hist, nxt_hist = batch.history[:, :-d], batch.history[:, d:]
        mean2 = agent.policy_mean(batch.next_obs, nxt_hist, target=True)
        noise = torch.randn(mean2.shape, generator=torch.Generator().manual_seed(7))
        a2 = (mean2 + (noise * cfg.target_noise).clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(-1.0, 1.0)
        qn = agent.q_values(batch.next_obs, a2, nxt_hist, target=True).numpy()  # [2, N]
        y = batch.reward.numpy() + (1.0 - batch.terminated.numpy()) * cfg.discount * qn.min(0)
        q = agent.q_values(batch.obs, batch.action, hist).numpy()
    want = (w.numpy() * (q - y) ** 2).mean(-1).sum()
    info = agent.td3_step(batch, weight=w, generator=torch.Generator().manual_seed(7))
    assert float(info["train/qf_loss"]) == pytest.approx(float(want), rel=1e-5)


def test_history_rewards_are_of_the_context_kind_and_the_rl_reward_of_the_rl_kind():
    """With RL on the dense reward and the context on the sparse one, a sampled batch's history windows and its
    context batch carry the sparse rewards (as the rollout's windows do) and its RL reward the dense one."""
    tr = tiny_mql(**{"reward.rl": "dense", "reward.context": "sparse", "reward.eval": "sparse"})
    h, d = tr.cfg.agent.history_length, tr.agent.d
    agent = tr.agent
    eps = rollout(tr.envs.get(1), agent, tr.split.train[:1], agent.prior(1).sample(), 20, tr.act_rng, False, "sparse")
    eps.rewards["sparse"][0, :] = np.arange(20, dtype=np.float32) + 1.0  # distinct from the dense reward
    tr.rl_buffer.add(np.array([0]), eps)
    tr.enc_buffer.add(np.array([0]), eps)
    batch, _ = tr.relabeler.sample(np.array([0]), np.random.default_rng(0), 1)
    hist = batch.rl.history.reshape(*batch.rl.history.shape[:2], h + 1, d)
    step = np.rint(hist[0, :, -1, agent.action_dim]).astype(int) - 1  # the newest element's reward names its step
    assert ((step >= 0) & (step < 20)).all()
    np.testing.assert_allclose(batch.rl.reward[0], eps.rewards["dense"][0, step], atol=1e-6)
    np.testing.assert_allclose(hist[0, :, -1, -tr.agent.obs_dim :], eps.obs[0, step], atol=1e-6)
    ctx_step = np.rint(batch.context.reward[0]).astype(int) - 1  # the context batch: the sparse reward too
    assert ((ctx_step >= 0) & (ctx_step < 20)).all()
    np.testing.assert_allclose(batch.context.obs[0], eps.obs[0, ctx_step], atol=1e-6)


def test_history_sampling_batch_fields_and_adaptation_tasks():
    """RL on the sparse reward, context on the dense one, two requested tasks (one with a single stored step):
    the batch's tasks, relabelled flags, RL reward kind, context reward kind and float32 windows; the adaptation
    draw reads every non-empty train task (a one-step task included) and no empty one."""
    tr = tiny_mql(**{"reward.rl": "sparse", "reward.context": "dense", "reward.eval": "sparse"})
    h, d, agent = tr.cfg.agent.history_length, tr.agent.d, tr.agent
    eps = rollout(tr.envs.get(2), agent, tr.split.train[:2], agent.prior(2).sample(), 20, tr.act_rng, False, "dense")
    eps.rewards["sparse"][:] = 1000.0 + np.arange(20, dtype=np.float32)  # names its step, differs from dense
    eps.rewards["dense"][:] = -np.arange(20, dtype=np.float32) - 1.0
    eps.valid[1, 1:] = False  # the second episode is one step long
    tr.rl_buffer.add(np.array([0, 2]), eps)
    tr.enc_buffer.add(np.array([0, 2]), eps)
    ids = np.array([0, 2])
    batch, info = tr.relabeler.sample(ids, np.random.default_rng(0), 1)
    assert info == {}
    np.testing.assert_array_equal(batch.tasks, tr.relabeler.ctx.train_tasks[ids])
    assert batch.relabeled.dtype == np.bool_ and batch.relabeled.shape == (2,) and not batch.relabeled.any()
    rl = batch.rl
    b = rl.reward.shape[1]
    assert rl.history.dtype == np.float32 and rl.history.shape == (2, b, (h + 1) * d)
    step = np.rint(rl.reward[0] - 1000.0).astype(int)  # the RL reward is the sparse one
    assert ((step >= 0) & (step < 20)).all()
    np.testing.assert_allclose(rl.obs[0], eps.obs[0, step], atol=1e-6)
    np.testing.assert_allclose(rl.reward[1], 1000.0)  # the one stored step of task 2
    hist = rl.history.reshape(2, b, h + 1, d)
    np.testing.assert_allclose(hist[0, :, -1, agent.action_dim], -step - 1.0)  # windows: the dense reward
    one = np.concatenate([eps.action[1, 0], [-1.0], eps.obs[1, 0]]).astype(np.float32)
    np.testing.assert_allclose(hist[1], np.broadcast_to(np.concatenate([np.zeros((h, d)), one[None]]), hist[1].shape))
    ctx_step = np.rint(-batch.context.reward[0] - 1.0).astype(int)  # the context reward is the dense one
    np.testing.assert_allclose(batch.context.obs[0], eps.obs[0, ctx_step], atol=1e-6)
    np.testing.assert_allclose(batch.context.reward[1], -1.0)
    draw = tr.relabeler.adaptation_data()(5)
    assert draw.reward.shape == (2, 5)  # tasks 0 and 2 (1, 3, ... are empty)
    np.testing.assert_allclose(draw.obs[1], np.broadcast_to(eps.obs[1, 0], draw.obs[1].shape), atol=1e-6)
    np.testing.assert_allclose(draw.reward[1], 1000.0)


def _random_batch(tr: Trainer, n: int, seed: int) -> TorchTransitions:
    g = torch.Generator().manual_seed(seed)
    h, d = tr.cfg.agent.history_length, tr.agent.d
    obs_dim, act_dim = tr.family.obs_dim, tr.family.action_dim

    def r(*s):
        return torch.randn(*s, generator=g)

    return TorchTransitions(
        r(n, obs_dim), r(n, act_dim).tanh(), r(n), r(n, obs_dim), (torch.arange(n) % 3 == 2).float(),
        torch.zeros(n), torch.zeros(n), r(n, act_dim), history=r(n, (h + 1) * d),
    )  # fmt: skip


def test_td3_target_smoothing_clips_the_noise_and_the_action_on_both_sides():
    """Target noise std 10 clipped at +-0.9, target action clamped to [-1, 1], target means near +-0.76: both clips
    bind on both sides (checked below), and the loss is the regression onto the target recomputed here."""
    tr = tiny_mql(**{"agent.target_noise": "10.0", "agent.noise_clip": "0.9"})
    agent, cfg = tr.agent, tr.cfg.agent
    batch, d = _random_batch(tr, 8, 1), agent.d
    with torch.no_grad():
        list(agent.target["actor"].parameters())[-1].copy_(torch.tensor([1.0, -1.0]))  # target means near +-0.76
        for p in list(agent.target["critic"].parameters())[-2:]:  # a target Q that the action moves visibly
            p.mul_(300.0)
        nxt_hist = batch.history[:, d:]
        mean2 = agent.policy_mean(batch.next_obs, nxt_hist, target=True).numpy()
        raw = 10.0 * torch.randn(mean2.shape, generator=torch.Generator().manual_seed(3)).numpy()
        noise = np.clip(raw, -0.9, 0.9)
        a2 = np.clip(mean2 + noise, -1.0, 1.0)
        assert (raw > 0.9).any() and (raw < -0.9).any() and (mean2 + noise > 1).any() and (mean2 + noise < -1).any()
        qn = agent.q_values(batch.next_obs, torch.from_numpy(a2).float(), nxt_hist, target=True).numpy()
        y = batch.reward.numpy() + (1.0 - batch.terminated.numpy()) * cfg.discount * qn.min(0)
        q = agent.q_values(batch.obs, batch.action, batch.history[:, :-d]).numpy()
    want = ((q - y) ** 2).mean(-1).sum()
    info = agent.td3_step(batch, generator=torch.Generator().manual_seed(3))
    assert float(info["train/qf_loss"]) == pytest.approx(float(want), rel=1e-5)
    assert float(info["train/q_mean"]) == pytest.approx(float(q.mean()), rel=1e-5)


def test_td3_policy_delay_weighted_actor_loss_proximal_terms_and_untouched_critic_gradients():
    tr = tiny_mql()
    agent = tr.agent
    batch, d = _random_batch(tr, 6, 2), agent.d
    w = torch.tensor([0.1, 2.0, 0.5, 1.0, 3.0, 0.0])
    with pytest.raises(ValueError, match=r"^MQL trains on transitions with their history windows \(Transitions\.hi"):
        agent.td3_step(TorchTransitions(**{**batch.__dict__, "history": None}))
    first = agent.td3_step(batch, weight=w, prox=0.5)  # prox without anchors: no term, no error
    assert agent.total_it == 1 and set(first) == {"train/qf_loss", "train/q_mean"}  # policy_delay 2
    anchors = [p.detach() + 0.01 for p in (*agent.actor_params(), *agent.critic_params())]
    n_actor, n_critic = (sum(p.numel() for p in ps) for ps in (agent.actor_params(), agent.critic_params()))
    plain = copy.deepcopy(agent)
    no_prox = copy.deepcopy(agent)
    seen = {}
    real_step = agent.critic_optim.step

    def spy_step(*a, **k):
        out = real_step(*a, **k)
        seen["grads"] = [p.grad.clone() for p in agent.critic_params()]
        seen["critic"] = copy.deepcopy(agent.critic)
        seen["critic_ctx"] = copy.deepcopy(agent.critic_ctx)
        seen["actor"] = (copy.deepcopy(agent.actor_ctx), copy.deepcopy(agent.actor))
        return out

    agent.critic_optim.step = spy_step  # type: ignore[method-assign]
    info = agent.td3_step(batch, weight=w, anchors=anchors, prox=0.3, generator=torch.Generator().manual_seed(0))
    assert agent.total_it == 2 and set(info) == {"train/qf_loss", "train/q_mean", "train/policy_loss"}
    for p, g in zip(agent.critic_params(), seen["grads"], strict=True):  # the actor step adds no critic gradient
        assert torch.equal(p.grad, g)
    base = plain.td3_step(batch, weight=w, generator=torch.Generator().manual_seed(0))
    both = no_prox.td3_step(batch, weight=w, anchors=anchors, generator=torch.Generator().manual_seed(0))
    for k in base:  # anchors without a coefficient: no term
        assert float(both[k]) == pytest.approx(float(base[k]), rel=1e-6)
    assert float(info["train/qf_loss"]) == pytest.approx(float(base["train/qf_loss"]) + 0.3 * 1e-4 * n_critic, rel=1e-5)
    with torch.no_grad():  # the actor loss: -mean(w * Q1(s, pi(s))) on the critic after its step, plus the term
        actx, actor = seen["actor"]
        hist = batch.history[:, :-d]
        a = torch.tanh(actor(torch.cat([batch.obs, actx(hist)], -1)))
        q1 = seen["critic"](torch.cat([batch.obs, a, seen["critic_ctx"](hist)], -1))[0, :, 0]
        want = -(w * q1).mean() + 0.3 * 1e-4 * n_actor
    assert float(info["train/policy_loss"]) == pytest.approx(float(want), rel=1e-5)
    assert abs(float((w * q1).mean() - w.mean() * q1.mean())) > 10 * 1e-5 * abs(float(want))  # weights matter
    third = agent.td3_step(batch)
    assert agent.total_it == 3 and "train/policy_loss" not in third
    fourth = agent.td3_step(batch, prox=0.5)  # an actor step with a coefficient but no anchors: no term
    assert agent.total_it == 4 and "train/policy_loss" in fourth


def test_update_is_one_td3_step_on_the_flat_batch_with_the_given_generator():
    tr = tiny_mql()
    tr.collect_iteration()
    raw, _ = tr.relabeler.sample(np.array([0, 1]), np.random.default_rng(0), 1)
    batch = raw.to_torch(tr.device)
    twin = copy.deepcopy(tr.agent)
    torch.manual_seed(123)
    got = tr.agent.update(batch, generator=torch.Generator().manual_seed(5))
    torch.manual_seed(456)
    want = twin.td3_step(flat(batch.rl), generator=torch.Generator().manual_seed(5))
    assert float(got["train/qf_loss"]) == float(want["train/qf_loss"])


def test_proximal_penalty_refuses_unequal_lengths():
    with pytest.raises(ValueError):
        proximal_penalty([torch.ones(2), torch.ones(1)], [torch.zeros(2)], 1.0)


def test_q_values_features_and_beliefs_by_hand():
    tr = tiny_mql(**{"agent.enable_beta_obs_cxt": "true"})
    agent = tr.agent
    batch, d = _random_batch(tr, 5, 4), agent.d
    with torch.no_grad():
        for p in agent.target.parameters():
            p.add_(0.05)
        hist = batch.history[:, :-d]
        for target, ctx, critic in (
            (False, agent.critic_ctx, agent.critic),
            (True, agent.target["critic_ctx"], agent.target["critic"]),
        ):
            q = agent.q_values(batch.obs, batch.action, hist, target=target)
            assert q.shape == (2, 5)
            want = critic(torch.cat([batch.obs, batch.action, ctx(hist)], -1))[..., 0]
            torch.testing.assert_close(q, want)
        f = agent.features(batch, agent.critic_ctx)
        torch.testing.assert_close(f, torch.cat([agent.critic_ctx(hist), batch.obs], -1))
    tr2 = tiny_mql()
    f2 = tr2.agent.features(batch, tr2.agent.critic_ctx)
    torch.testing.assert_close(f2, tr2.agent.critic_ctx(hist).detach())
    ctx = TorchTransitions(*(torch.zeros(3, 7, *s) for s in ((2,), (2,), (), (2,), (), (), (), (2,))))
    for belief in (agent.prior(3), agent.infer(ctx), agent.online_belief(3)):
        z = belief.sample()
        assert z.shape == (3, tr.cfg.agent.history_length * d) and not z.any()


def test_log_prob_is_the_gaussian_density_around_the_actor():
    tr = tiny_mql(**{"agent.expl_noise": "0.3"})
    agent = tr.agent
    g = torch.Generator().manual_seed(0)
    obs, z = torch.randn(4, 2, generator=g), torch.randn(4, agent.latent_dim, generator=g)
    pre = torch.randn(4, 2, generator=g)
    with torch.no_grad():
        mean = agent.policy_mean(obs, z).numpy()
    a = np.tanh(pre.numpy())
    want = (-0.5 * ((a - mean) / 0.3) ** 2 - np.log(0.3) - 0.5 * np.log(2 * np.pi)).sum(-1)
    np.testing.assert_allclose(agent.log_prob(obs, z, pre).detach().numpy(), want, rtol=1e-5)
    act = agent.act(obs, z, generator=torch.Generator().manual_seed(1))
    noise = torch.randn(4, 2, generator=torch.Generator().manual_seed(1)).numpy()
    stored = np.clip(mean + 0.3 * noise, -1, 1)
    np.testing.assert_allclose(act.action.numpy(), stored, atol=1e-5)
    want = (-0.5 * ((act.action.numpy() - mean) / 0.3) ** 2 - np.log(0.3) - 0.5 * np.log(2 * np.pi)).sum(-1)
    np.testing.assert_allclose(act.log_prob.numpy(), want, rtol=1e-5)


def test_episode_windows_in_float64_and_a_one_step_first_episode():
    obs = torch.tensor([[1.0], [2.0], [3.0]], dtype=torch.float64)
    action = torch.tensor([[10.0], [20.0], [30.0]], dtype=torch.float64)
    reward = torch.tensor([100.0, 200.0, 300.0], dtype=torch.float64)
    starts = torch.tensor([True, True, False])
    out = episode_windows(obs, action, reward, starts, 1)
    assert out.dtype == torch.float64
    want = [[0, 0, 0, 10, 100, 1], [0, 0, 0, 20, 200, 2], [20, 200, 2, 30, 300, 3]]
    np.testing.assert_array_equal(out.numpy(), np.array(want, np.float64))


def test_new_task_transitions_start_an_episode_after_every_terminal_or_truncated_step():
    """Steps 0..5 with step 1 terminated, step 3 truncated only, step 4 both; step 5 invalid."""
    n = 6
    obs = torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 2)
    action = -obs
    reward = 10 + torch.arange(n, dtype=torch.float32)
    term = torch.tensor([0.0, 1.0, 0.0, 0.0, 1.0, 0.0])
    trunc = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 0.0])
    ctx = TorchTransitions(obs[None], action[None], reward[None], obs[None] + 1, term[None], trunc[None],
                           torch.zeros(1, n), action[None])  # fmt: skip
    valid = torch.tensor([[1, 1, 1, 1, 1, 0]])
    out = new_task_transitions(ctx, valid, 2)
    starts = torch.tensor([True, False, True, False, True, True])
    want = episode_windows(obs, action, reward, starts, 2)[:5]
    torch.testing.assert_close(out.history, want)
    torch.testing.assert_close(out.reward, reward[:5])
    torch.testing.assert_close(out.truncated, trunc[:5])


def test_adaptation_phases_recomputed_by_hand():
    """Spying on td3_step and the meta-training draws: the classifier refitted here on the meta-trained actor
    GRU's features (the default ``propensity_context``) gives the ESS, the mean beta and every main-phase weight;
    the requested sizes, the phases' batches, anchors, coefficient and generator are the documented ones."""
    from metarelabel.evaluate import episode_context

    tr = tiny_mql()
    tr.collect_iteration()
    tr.train_steps(3)
    agent, cfg, d = tr.agent, tr.cfg.agent, tr.agent.d
    eps = rollout(tr.envs.get(1), agent, tr.split.test[:1], agent.prior(1).sample(), 20, tr.act_rng)
    ctx, valid = episode_context(eps, "sparse", tr.device), torch.from_numpy(eps.valid)
    draw, calls, drawn = tr.relabeler.adaptation_data(), [], []

    def data(n):
        calls.append(n)
        drawn.append(draw(n))
        return drawn[-1]

    steps, real = [], agent.td3_step

    def spy(batch, weight=None, anchors=None, prox=0.0, generator=None):
        steps.append((batch, weight, anchors, prox, generator))
        return real(batch, weight=weight, anchors=anchors, prox=prox, generator=generator)

    ctx0 = copy.deepcopy(agent.actor_ctx)
    params0 = [p.detach().clone() for p in (*agent.actor_params(), *agent.critic_params())]
    agent.td3_step = spy  # type: ignore[method-assign]
    g = torch.Generator().manual_seed(0)
    info = agent.adapt(ctx, valid, data, generator=g)
    n_train, new = drawn[0].reward.shape[0], new_task_transitions(ctx, valid, cfg.history_length)
    n_new = new.reward.shape[0]
    per_main = -(-cfg.sample_mult * cfg.adapt_batch_size // n_train)
    assert n_train == 4 and calls == [1, n_new // n_train + 2, 1] + [per_main] * cfg.main_snap_iter_nums
    with torch.no_grad():
        old = flat(drawn[1].to_torch(tr.device))
        x = torch.cat([ctx0(new.history[:, :-d]), ctx0(old.history[:, :-d])])
        y = torch.cat([-torch.ones(n_new), torch.ones(old.reward.shape[0])])
        w, b = fit_logistic(x, y, cfg.lam_csc)
        w, b = w.float(), b.float()
        beta_old = propensity(ctx0(old.history[:, :-d]) @ w + b, cfg.beta_clip, cfg.beta_cutoff)
    assert set(info) == {"adapt/n_new", "adapt/ess", "adapt/beta_mean", "adapt/prox_coef"}
    assert info["adapt/ess"] == pytest.approx(effective_sample_size(beta_old), rel=1e-4)
    assert info["adapt/beta_mean"] == pytest.approx(float(beta_old.mean()), rel=1e-4)
    assert info["adapt/prox_coef"] == cfg.prox_coef and info["adapt/n_new"] == n_new
    assert len(steps) == cfg.snap_iter_nums + cfg.main_snap_iter_nums
    for batch, weight, anchors, prox, gen in steps[: cfg.snap_iter_nums]:  # the new task's data alone
        torch.testing.assert_close(batch.history, new.history)
        assert weight is None and anchors is None and prox == 0.0 and gen is g
    for i, (batch, weight, anchors, prox, gen) in enumerate(steps[cfg.snap_iter_nums :]):
        want = flat(drawn[3 + i].to_torch(tr.device))
        torch.testing.assert_close(batch.history, want.history)
        with torch.no_grad():
            beta = propensity(ctx0(want.history[:, :-d]) @ w + b, cfg.beta_clip, cfg.beta_cutoff)
        torch.testing.assert_close(weight, beta, rtol=1e-5, atol=1e-6)
        assert prox == cfg.prox_coef and gen is g and len(anchors) == len(params0)
        for a, p in zip(anchors, params0, strict=True):
            assert torch.equal(a, p)
    steps.clear()
    info = agent.adapt(ctx, valid, None, generator=g)  # no meta-training data: the first phase only
    assert set(info) == {"adapt/n_new", "adapt/prox_coef"} and len(steps) == cfg.snap_iter_nums


def test_agent_construction_from_its_generator():
    """Networks drawn in order from the given generator only (the global RNG reseeded in between plays no
    part), with the configured sizes; targets are frozen copies; each optimizer holds its side at ``lr``."""
    from metarelabel.agents.mql import ContextGRU, MQLAgent, MQLConfig
    from metarelabel.agents.networks import MLP, EnsembleMLP

    cfg = MQLConfig(net_size=7, n_layers=2, context_hidden=3, history_length=4, lr=0.02)  # fan-in 5 != 7 units
    torch.manual_seed(0)
    agent = MQLAgent(2, 1, cfg, torch.device("cpu"), torch.Generator().manual_seed(9))
    torch.manual_seed(1)
    g = torch.Generator().manual_seed(9)
    refs = [ContextGRU(4, 3, g), MLP(5, 1, [7, 7], g, init="fan_in"), ContextGRU(4, 3, g)]
    refs.append(EnsembleMLP(2, 6, 1, [7, 7], g, init="fan_in"))
    names = ("actor_ctx", "actor", "critic_ctx", "critic")
    for name, ref in zip(names, refs, strict=True):
        mine, theirs = getattr(agent, name).state_dict(), ref.state_dict()
        assert mine.keys() == theirs.keys()
        for k in mine:
            assert torch.equal(mine[k], theirs[k]), (name, k)
            assert torch.equal(agent.target[name].state_dict()[k], theirs[k]), (name, k)
    assert agent.d == 4 and agent.latent_dim == 16 and agent.total_it == 0 and agent.device == torch.device("cpu")
    own_ids = {id(p) for p in (*agent.actor_params(), *agent.critic_params())}
    assert not own_ids & {id(p) for p in agent.target.parameters()}  # copies, not shared parameters
    assert all(p.requires_grad for p in (*agent.actor_params(), *agent.critic_params()))
    assert not any(p.requires_grad for p in agent.target.parameters())
    for opt, params in ((agent.actor_optim, agent.actor_params()), (agent.critic_optim, agent.critic_params())):
        assert [id(p) for p in opt.param_groups[0]["params"]] == [id(p) for p in params]
        assert opt.param_groups[0]["lr"] == 0.02 and len(opt.param_groups) == 1
    ids = {id(p) for p in agent.actor_params()} | {id(p) for p in agent.critic_params()}
    own = [p for n, p in agent.named_parameters() if not n.startswith("target.")]
    assert ids == {id(p) for p in own} and len(ids) == len(agent.actor_params()) + len(agent.critic_params())


def test_context_gru_by_hand():
    """Uniform(+-1/sqrt(hidden)) weights from the generator, and the last hidden state of a GRU run over the
    window's ``H`` elements (NumPy recursion), for leading dimensions [2, 3]."""
    from metarelabel.agents.mql import ContextGRU

    d, hid, h = 3, 4, 5
    gru = ContextGRU(d, hid, torch.Generator().manual_seed(2))
    g = torch.Generator().manual_seed(2)
    bound = 1.0 / np.sqrt(hid)
    for p in gru.gru.parameters():
        torch.testing.assert_close(p.detach(), torch.rand(p.shape, generator=g) * 2 * bound - bound)
    ps = [p.detach().numpy() for p in gru.gru.parameters()]
    assert all(np.abs(p).max() <= bound for p in ps) and min(p.min() for p in ps) < -0.8 * bound
    wih, whh, bih, bhh = (p.detach().double().numpy() for p in (gru.gru.weight_ih_l0, gru.gru.weight_hh_l0,
                                                                 gru.gru.bias_ih_l0, gru.gru.bias_hh_l0))  # fmt: skip
    window = torch.randn(2, 3, h * d, generator=torch.Generator().manual_seed(3))
    x = window.double().numpy().reshape(6, h, d)
    state = np.zeros((6, hid))

    def sig(v):
        return 1 / (1 + np.exp(-v))

    for t in range(h):
        gi, gh = x[:, t] @ wih.T + bih, state @ whh.T + bhh
        r, z = sig(gi[:, :hid] + gh[:, :hid]), sig(gi[:, hid : 2 * hid] + gh[:, hid : 2 * hid])
        n = np.tanh(gi[:, 2 * hid :] + r * gh[:, 2 * hid :])
        state = (1 - z) * n + z * state
    out = gru(window).detach().numpy()
    assert out.shape == (2, 3, hid)
    np.testing.assert_allclose(out.reshape(6, hid), state, atol=1e-5)


def test_advance_and_policy_mean_by_hand():
    tr = tiny_mql()
    agent, d = tr.agent, tr.agent.d
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2, agent.latent_dim, generator=g)
    obs, action, reward = torch.randn(2, 2, generator=g), torch.randn(2, 2, generator=g), torch.tensor([5.0, 6.0])
    want = np.concatenate([z.numpy()[:, d:], action.numpy(), reward.numpy()[:, None], obs.numpy()], -1)
    np.testing.assert_array_equal(agent.advance(z, obs, action, reward).numpy(), want)
    with torch.no_grad():
        for p in agent.target.parameters():
            p.add_(0.05)
        for target, ctx, actor in ((False, agent.actor_ctx, agent.actor),
                                   (True, agent.target["actor_ctx"], agent.target["actor"])):  # fmt: skip
            want = torch.tanh(actor(torch.cat([obs, ctx(z)], -1)))
            torch.testing.assert_close(agent.policy_mean(obs, z, target=target), want)
        assert not torch.allclose(agent.policy_mean(obs, z), agent.policy_mean(obs, z, target=True))


def test_config_check_names_each_setting_and_keeps_its_bounds():
    from dataclasses import replace

    from metarelabel.agents.mql import MQLConfig
    from metarelabel.config.schema import ConfigError

    base = MQLConfig()
    positive = ("net_size", "n_layers", "context_hidden", "history_length", "lr", "policy_delay", "sample_mult",
                "adapt_batch_size", "lam_csc")  # fmt: skip
    for name in positive:
        with pytest.raises(ConfigError, match=rf"^{name}: must be > 0, got 0$"):
            replace(base, **{name: 0}).check()
    for name in ("target_noise", "noise_clip", "expl_noise", "beta_clip", "beta_cutoff", "prox_coef",
                 "snap_iter_nums", "main_snap_iter_nums"):  # fmt: skip
        replace(base, **{name: 0}).check()
        with pytest.raises(ConfigError, match=rf"^{name}: must be >= 0, got -1$"):
            replace(base, **{name: -1}).check()
    for v in (0.0, 1.0):
        replace(base, discount=v).check()
    with pytest.raises(ConfigError, match=r"^discount: must be in \[0, 1\], got 1.5$"):
        replace(base, discount=1.5).check()
    replace(base, soft_target_tau=1.0).check()
    for v in (0.0, 1.5):
        with pytest.raises(ConfigError, match=rf"^soft_target_tau: must be in \(0, 1\], got {v!r}$"):
            replace(base, soft_target_tau=v).check()


def test_propensity_keeps_a_weight_equal_to_the_cutoff():
    at = float(torch.exp(-torch.tensor(0.5)))
    got = propensity(torch.tensor([0.5, 0.6, -3.0]), 2.0, at).numpy()
    np.testing.assert_allclose(got, [at, 0.0, np.exp(2.0)], rtol=1e-6)


def test_fit_logistic_reaches_the_optimum_of_an_ill_conditioned_problem():
    """Features on scales 0.1 to 10 with an offset, C = 5: the returned (w, b), float64, zero the objective's
    gradient (written out by hand) to 1e-5; 20 L-BFGS iterations or a looser change tolerance would not. And a
    separable problem on a large scale, where L-BFGS needs its line search."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 6)) @ np.diag([10, 3, 1, 0.3, 0.1, 5.0]) + 2.0
    y = np.where(x[:, 0] / 10 + x[:, 2] + rng.normal(size=60) * 0.5 > 0.2, 1.0, -1.0)
    c = 5.0
    w, b = fit_logistic(torch.tensor(x), torch.tensor(y), c)
    assert w.dtype == torch.float64 and b.dtype == torch.float64 and w.shape == (6,) and b.shape == ()
    f = x @ w.numpy() + float(b)
    s = -y / (1 + np.exp(y * f))  # d/df log(1 + exp(-y f))
    grad = np.r_[c * x.T @ s + w.numpy(), c * s.sum()]
    assert np.abs(grad).max() < 1e-5
    # separable data on a scale of 100 (C = 10): fixed unit steps without the line search diverge here
    x = np.random.default_rng(1).normal(size=(40, 3)) * 100 + 300
    y = np.where(x[:, 0] > 300, 1.0, -1.0)
    w, b = fit_logistic(torch.tensor(x), torch.tensor(y), 10.0)
    f = x @ w.numpy() + float(b)
    s = -y / (1 + np.exp(np.minimum(y * f, 700)))
    assert np.abs(np.r_[10.0 * x.T @ s + w.numpy(), 10.0 * s.sum()]).max() < 1e-4


# ---------------------------------------------------------------------- act: TD3's behaviour policy


def _small_agent(expl_noise: float, device: str = "cpu"):
    from metarelabel.agents.mql import MQLAgent, MQLConfig

    cfg = MQLConfig(net_size=8, n_layers=1, context_hidden=3, history_length=2, expl_noise=expl_noise)
    return MQLAgent(2, 3, cfg, torch.device(device), torch.Generator().manual_seed(5))


def _inputs(agent, n: int, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 2, generator=g, dtype=dtype), torch.randn(n, agent.latent_dim, generator=g, dtype=dtype))


def _gauss_lp(a: np.ndarray, mean: np.ndarray, s: float) -> np.ndarray:
    return (-0.5 * ((a - mean) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)).sum(-1)


def test_act_adds_clipped_noise_from_the_given_generator_and_stores_clipped_actions_inside_the_bound():
    """Stochastic act: ``clip(mean + s * N(0, 1), -1, 1)`` with the noise drawn from the caller's generator (the
    global RNG untouched), stored as ``tanh(pre_tanh)`` with a clipped action sitting at ``+-(1 - 1e-6)`` (a finite
    ``pre_tanh = atanh(1 - 1e-6)``); ``log_prob`` is the N(mean, s^2) density of the stored action."""
    s, n = 0.7, 64
    agent = _small_agent(s)
    obs, z = _inputs(agent, n)
    with torch.no_grad():
        mean = agent.policy_mean(obs, z).numpy()
    noise = torch.randn(n, 3, generator=torch.Generator().manual_seed(11)).numpy()
    raw = mean + np.float32(s) * noise
    bound = np.float32(1.0 - 1e-6)
    assert (raw < -1).any() and (raw > 1).any() and (np.abs(raw) < 1).any()  # both clips and the interior are hit
    stored = np.clip(raw, -bound, bound)
    torch.manual_seed(123)
    global_state = torch.get_rng_state()
    out = agent.act(obs, z, generator=torch.Generator().manual_seed(11))
    assert torch.equal(torch.get_rng_state(), global_state)
    assert out.action.shape == (n, 3) and out.pre_tanh.shape == (n, 3) and out.log_prob.shape == (n,)
    assert torch.isfinite(out.pre_tanh).all()
    np.testing.assert_allclose(out.pre_tanh.numpy(), np.arctanh(stored.astype(np.float64)), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.action.numpy(), stored, rtol=0, atol=2e-7)
    clipped = np.abs(raw) >= 1
    np.testing.assert_allclose(np.abs(out.action.numpy()[clipped]), 1.0 - 1e-6, rtol=0, atol=2e-7)
    np.testing.assert_allclose(np.abs(out.pre_tanh.numpy()[clipped]), np.arctanh(float(bound)), rtol=1e-5)
    np.testing.assert_allclose(out.log_prob.numpy(), _gauss_lp(out.action.numpy(), mean, s), rtol=1e-5)
    again = agent.act(obs, z, generator=torch.Generator().manual_seed(11))
    assert torch.equal(again.action, out.action) and torch.equal(again.pre_tanh, out.pre_tanh)
    other = agent.act(obs, z, generator=torch.Generator().manual_seed(12))
    assert not torch.allclose(other.action, out.action)


def test_deterministic_act_is_the_actors_action_with_zero_log_prob_and_no_draw():
    """Deterministic act: the actor's action itself (a huge expl_noise would show any noise), ``pre_tanh`` its
    atanh, ``log_prob`` exactly ``0`` per row, and neither the generator nor the global RNG advances."""
    agent = _small_agent(50.0)
    obs, z = _inputs(agent, 5, seed=1)
    with torch.no_grad():
        mean = agent.policy_mean(obs, z).numpy()
    g = torch.Generator().manual_seed(3)
    gen_state, global_state = g.get_state(), torch.get_rng_state()
    out = agent.act(obs, z, deterministic=True, generator=g)
    assert torch.equal(g.get_state(), gen_state) and torch.equal(torch.get_rng_state(), global_state)
    np.testing.assert_allclose(out.action.numpy(), mean, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out.pre_tanh.numpy(), np.arctanh(mean.astype(np.float64)), rtol=1e-4, atol=1e-5)
    assert out.log_prob.shape == (5,) and torch.equal(out.log_prob, torch.zeros(5))


def test_act_draws_the_noise_in_the_actors_dtype_whatever_the_default_dtype():
    """The actor's action is float32 (the MLP's output); with torch's default dtype set to float64 the noise is
    still a float32 draw of the generator, so the action, pre_tanh and log_prob stay float32 (a default-dtype draw
    would make them float64) and equal the float32 recomputation."""
    s = 0.1
    agent = _small_agent(s)
    obs, z = _inputs(agent, 6, seed=2)
    with torch.no_grad():
        mean = agent.policy_mean(obs, z).numpy()
    noise = torch.randn(6, 3, generator=torch.Generator().manual_seed(4)).numpy()
    want = mean + np.float32(s) * noise  # float32 arithmetic, |want| < 1: no clip
    assert want.dtype == np.float32 and np.abs(want).max() < 0.9
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        out = agent.act(obs, z, generator=torch.Generator().manual_seed(4))
    finally:
        torch.set_default_dtype(old)
    assert out.action.dtype == out.pre_tanh.dtype == out.log_prob.dtype == torch.float32
    np.testing.assert_allclose(out.action.numpy(), want, rtol=0, atol=3e-8)
    np.testing.assert_allclose(out.log_prob.numpy(), _gauss_lp(want.astype(np.float64), mean, s), rtol=1e-5)


@pytest.mark.parametrize("deterministic", [False, True])
def test_act_runs_on_the_agents_device(deterministic):
    """On torch's data-less meta device (a stand-in for an accelerator): the noise, the action, pre_tanh and
    log_prob (the zeros of a deterministic act too) all stay on the agent's device."""
    agent = _small_agent(0.2, "meta")
    obs, z = torch.zeros(4, 2, device="meta"), torch.zeros(4, agent.latent_dim, device="meta")
    out = agent.act(obs, z, deterministic=deterministic, generator=torch.Generator().manual_seed(0))
    for t, shape in ((out.action, (4, 3)), (out.pre_tanh, (4, 3)), (out.log_prob, (4,))):
        assert t.device.type == "meta" and tuple(t.shape) == shape


def _spy_adaptation(tr: Trainer) -> list[tuple[int, int]]:
    """Run one adaptation of ``tr``'s agent on a test-task episode; return ``(len(actor_optim.state),
    len(critic_optim.state))`` seen by every TD3 step it takes."""
    from metarelabel.evaluate import episode_context

    agent = tr.agent
    eps = rollout(tr.envs.get(1), agent, tr.split.test[:1], agent.prior(1).sample(), 20, tr.act_rng)
    ctx, valid = episode_context(eps, "sparse", tr.device), torch.from_numpy(eps.valid)
    seen, real = [], agent.td3_step

    def spy(*args, **kw):
        seen.append((len(agent.actor_optim.state), len(agent.critic_optim.state)))
        return real(*args, **kw)

    agent.td3_step = spy  # type: ignore[method-assign]
    agent.adapt(ctx, valid, tr.relabeler.adaptation_data(), generator=torch.Generator().manual_seed(0))
    return seen


def test_adaptation_starts_from_empty_optimizer_states():
    """Meta-training leaves Adam moments in both optimizers; the adaptation's first TD3 step sees neither (the
    reference builds new Adam optimizers at the start of ``adapt``), and its own steps then fill them."""
    tr = tiny_mql(**{"agent.policy_delay": "1"})
    tr.collect_iteration()
    tr.train_steps(3)
    n_actor, n_critic = len(tr.agent.actor_params()), len(tr.agent.critic_params())
    assert (len(tr.agent.actor_optim.state), len(tr.agent.critic_optim.state)) == (n_actor, n_critic)
    seen = _spy_adaptation(tr)
    assert seen[0] == (0, 0)
    assert seen[1] == (n_actor, n_critic)  # the first step (actor and critic, policy_delay 1) filled both again


@pytest.mark.parametrize("which", ["actor", "critic"])
def test_propensity_features_are_the_chosen_networks_meta_trained_gru(which, monkeypatch):
    """The classifier's features come from a copy of the actor's GRU by default (the reference's
    ``actor.get_conext_feats``), or of the critic's with ``propensity_context=critic``; the copy is taken before
    the adaptation changes the weights, and every call of ``features`` during the adaptation gets it."""
    over = {} if which == "actor" else {"agent.propensity_context": "critic"}
    tr = tiny_mql(**over)
    assert tr.cfg.agent.propensity_context == which
    tr.collect_iteration()
    tr.train_steps(2)
    agent = tr.agent
    chosen = agent.actor_ctx if which == "actor" else agent.critic_ctx
    want = {k: v.clone() for k, v in chosen.state_dict().items()}
    used, real = [], agent.features

    def spy(batch, ctx):
        used.append(ctx)
        return real(batch, ctx)

    monkeypatch.setattr(agent, "features", spy)
    _spy_adaptation(tr)
    assert used and all(m is used[0] for m in used)
    assert used[0] is not agent.actor_ctx and used[0] is not agent.critic_ctx  # a frozen copy
    got = used[0].state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)


def test_defaults_are_the_released_cheetah_vel_command_and_paper_presets_take_each_familys():
    """MQLConfig's defaults are run_script.py's cheetah_vel values; on a reference-sized preset mql_preset gives
    MQL two layers of 300 (not PEARL's three) and the family's released settings; CPU-sized presets are kept."""
    from dataclasses import asdict

    from metarelabel.agents.mql import MQLConfig
    from metarelabel.config.presets_mql import NET, RELEASED, mql_preset

    d = MQLConfig()
    cheetah_vel = {
        "net_size": 300, "n_layers": 2, "context_hidden": 15, "history_length": 20, "lr": 1e-3, "discount": 0.99,
        "soft_target_tau": 0.005, "policy_delay": 2, "target_noise": 0.3, "noise_clip": 0.5, "expl_noise": 0.3,
        "beta_clip": 1.0, "lam_csc": 0.1, "enable_beta_obs_cxt": False, "snap_iter_nums": 10,
        "main_snap_iter_nums": 100, "sample_mult": 5, "adapt_batch_size": 256, "prox_coef": 0.1,
        "use_ess_clipping": False, "propensity_context": "actor",
    }  # fmt: skip
    assert {k: v for k, v in asdict(d).items() if k != "beta_cutoff"} == cheetah_vel
    assert {k: getattr(d, k) for k in RELEASED["cheetah-vel"]} == RELEASED["cheetah-vel"]
    assert RELEASED["walker2d-params"]["lr"] == 8e-4 and RELEASED["ant-goal"]["history_length"] == 40
    for family in ("cheetah-dir", "point-robot"):
        pearl = make_config(family, "paper", "pearl")
        assert pearl.agent.n_layers == 3
        got = mql_preset(make_config(family, "paper", "mql"), pearl).agent
        want = {**NET, **RELEASED.get(family, {})}
        assert {k: getattr(got, k) for k in want} == want
        assert got.discount == pearl.agent.discount  # the family's discount is kept
        if family == "point-robot":  # no released command: the defaults
            assert asdict(got) == {**asdict(d), "discount": pearl.agent.discount}
        fast = make_config(family, "fast", "mql")
        assert mql_preset(fast, make_config(family, "fast", "pearl")) == fast


RUN_SCRIPT = {
    "cheetah-vel": "policy_freq 2 expl_noise 0.3 history_length 20 beta_clip 1 main_snap_iter_nums 100 "
    "snap_iter_nums 10 lam_csc 0.1 lr 0.001 sample_mult 5 hiddens_conext 15 policy_noise 0.3",
    "cheetah-dir": "policy_freq 2 expl_noise 0.3 history_length 20 beta_clip 1.5 main_snap_iter_nums 50 "
    "snap_iter_nums 10 lam_csc 0.5 hiddens_conext 20 lr 0.0003 sample_mult 10 policy_noise 0.3",
    "ant-dir": "policy_freq 4 expl_noise 0.2 history_length 25 beta_clip 1.2 main_snap_iter_nums 400 "
    "snap_iter_nums 5 lam_csc 0.05 lr 0.0003 sample_mult 5 hiddens_conext 30 policy_noise 0.4",
    "ant-goal": "policy_freq 4 expl_noise 0.3 history_length 40 beta_clip 2 main_snap_iter_nums 150 "
    "snap_iter_nums 10 lam_csc 0.1 lr 0.0004 sample_mult 1 enable_beta_obs_cxt hiddens_conext 40 policy_noise 0.3",
    "humanoid-dir": "policy_freq 3 expl_noise 0.2 history_length 15 beta_clip 2 main_snap_iter_nums 15 "
    "snap_iter_nums 5 lam_csc 0.1 lr 0.0003 sample_mult 5 enable_beta_obs_cxt hiddens_conext 20 policy_noise 0.3",
    "walker2d-params": "policy_freq 3 expl_noise 0.2 history_length 10 beta_clip 1.1 main_snap_iter_nums 400 "
    "snap_iter_nums 10 lam_csc 0.06 hiddens_conext 30 lr 0.0008 enable_beta_obs_cxt sample_mult 5 policy_noise 0.2",
}
"""The MQL flags of the reference's released commands (amazon-science/meta-q-learning ``run_script.py``; walker:
``walker-rand-params``), in its flag names; every command also has ``--hidden_sizes 300 300``."""
FLAG_TO_FIELD = {"policy_freq": "policy_delay", "hiddens_conext": "context_hidden", "policy_noise": "target_noise"}


def _flags(line: str) -> dict[str, object]:
    words, out, i = line.split(), {}, 0
    while i < len(words):
        name = FLAG_TO_FIELD.get(words[i], words[i])
        if name == "enable_beta_obs_cxt":  # a switch
            out[name], i = True, i + 1
        else:
            out[name], i = float(words[i + 1]), i + 2
    return out


@pytest.mark.parametrize("family", sorted(RUN_SCRIPT))
def test_paper_presets_take_the_families_released_command(family):
    from metarelabel.config.presets_mql import mql_preset

    got = mql_preset(make_config(family, "paper", "mql"), make_config(family, "paper", "pearl")).agent
    want = {"enable_beta_obs_cxt": False, **_flags(RUN_SCRIPT[family]), "net_size": 300, "n_layers": 2}
    assert {k: getattr(got, k) for k in want} == want


def test_propensity_context_names_the_setting_when_it_is_neither_network():
    from metarelabel.agents.mql import MQLConfig
    from metarelabel.config.schema import ConfigError

    MQLConfig(propensity_context="critic").check()
    with pytest.raises(ConfigError, match=r"^propensity_context: must be actor or critic, got 'value'$"):
        MQLConfig(propensity_context="value").check()  # type: ignore[arg-type]
