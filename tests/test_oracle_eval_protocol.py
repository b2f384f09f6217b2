"""Oracle tests of the online-adaptation protocol with a recording stub agent: which trajectories act with the
prior, which with the belief given which context, and what the reported returns are made of."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import metarelabel.evaluate as evaluate_mod
from metarelabel.agents.base import Action
from metarelabel.collect import RolloutRng
from metarelabel.config.schema import EvalConfig
from metarelabel.envs.point_robot import PointRobot

PRIOR_Z = -1.0


class ConstBelief:
    def __init__(self, z: torch.Tensor) -> None:
        self.z = z

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.z.clone()


class RecordingBelief:
    """Online belief whose latent is the number of context transitions it has been given (per episode slot)."""

    def __init__(self, n: int) -> None:
        self.count = torch.zeros(n, 1)
        self.observed: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.contexts: list = []

    def observe(self, context, valid: torch.Tensor) -> None:
        self.contexts.append(context)
        self.observed.append(
            (context.obs.numpy().copy(), context.reward.numpy().copy(), context.next_obs.numpy().copy(), valid.numpy())
        )
        self.count += valid.sum(1, keepdim=True).float()

    def current(self) -> ConstBelief:
        return ConstBelief(self.count.clone())


class StubAgent:
    """Acts deterministically from the observation; records every latent it is asked to act with."""

    action_dim, latent_dim = 2, 1
    device = torch.device("cpu")
    adapts_at_test_time = False  # the protocol of an agent that adapts by inference only (PEARL's)

    def __init__(self) -> None:
        self.beliefs: list[RecordingBelief] = []
        self.prior_calls = 0

    def prior(self, n: int) -> ConstBelief:
        self.prior_calls += 1
        return ConstBelief(torch.full((n, 1), PRIOR_Z))

    def online_belief(self, n: int) -> RecordingBelief:
        self.beliefs.append(RecordingBelief(n))
        return self.beliefs[-1]

    def advance(self, z, obs, action, reward):
        return z  # a latent fixed per episode

    def act(self, obs, z, deterministic=False, generator=None) -> Action:
        a = torch.tanh(0.3 - obs + 0.01 * z)  # towards (0.3, 0.3), a little differently for every latent
        return Action(a, torch.zeros(obs.shape[0]), a)


@pytest.mark.parametrize("n_exp", [0, 2])
def test_prior_then_posterior_of_all_earlier_trajectories_of_the_same_run(monkeypatch, n_exp):
    fam = PointRobot(horizon=5, success_radius=0.5)
    h = fam.horizon
    cfg = EvalConfig(num_evals=2, num_steps_per_eval=3 * h + 1, num_exp_traj_eval=n_exp, deterministic=True)
    tasks = np.array([[0.3, 0.3], [-0.5, 0.8]])  # the first goal is reached, the second not
    played: list[tuple[np.ndarray, object]] = []
    real_rollout = evaluate_mod.rollout

    def recording_rollout(env, agent, slot_tasks, z, horizon, rng, deterministic=False, **kw):
        eps = real_rollout(env, agent, slot_tasks, z, horizon, rng, deterministic, **kw)
        played.append((z.numpy().copy(), eps))
        return eps

    monkeypatch.setattr(evaluate_mod, "rollout", recording_rollout)
    agent = StubAgent()
    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    res = evaluate_mod.adapt_online(fam, fam.make_env(4), agent, tasks, cfg, "sparse", "dense", rng)

    n_traj = math.ceil(cfg.num_steps_per_eval / h)
    assert len(played) == n_traj == 4 and res.n_nominal == 4 and res.returns.shape == (2, 2, 4)
    belief = agent.beliefs[0]
    for k, (z, _) in enumerate(played):
        # the first n_exp trajectories draw z from the prior; trajectory k >= n_exp from the belief given the
        # k earlier trajectories of the same run (k * h context transitions), never from another run's
        want = PRIOR_Z if k < n_exp else k * h
        np.testing.assert_array_equal(z, np.full((4, 1), want), err_msg=f"trajectory {k}")
    # the context folded in is exactly the earlier trajectories, in order, with the *context* reward kind
    eps_seen = [e for _, e in played[:-1]]
    assert len(belief.observed) == len(eps_seen)
    for (obs, rew, nxt, valid), ctx, eps in zip(belief.observed, belief.contexts, eps_seen, strict=True):
        np.testing.assert_array_equal(obs, eps.obs)
        for f in ("action", "terminated", "truncated", "log_prob", "pre_tanh"):
            np.testing.assert_array_equal(getattr(ctx, f).numpy(), getattr(eps, f), err_msg=f)
        np.testing.assert_array_equal(nxt, eps.next_obs)
        np.testing.assert_array_equal(rew, eps.rewards["sparse"])
        assert valid.all()
    # returns are per-trajectory sums of the *eval* reward kind, slot s = task * num_evals + run
    for k, (_, eps) in enumerate(played):
        per_slot = eps.rewards["dense"].sum(1).reshape(2, 2)
        np.testing.assert_allclose(res.returns[..., k], per_slot, rtol=1e-6)
        np.testing.assert_array_equal(res.success[..., k], fam.episode_success(eps.success, eps.valid).reshape(2, 2))
    np.testing.assert_allclose(res.last_return, res.returns[..., -1])
    summary = res.summary("eval_test", "AverageReturn_all_test_tasks")
    np.testing.assert_allclose(summary["AverageReturn_all_test_tasks"], res.returns[..., -1].mean(), rtol=1e-9)
    np.testing.assert_allclose(summary["eval_test/return_first"], res.returns[..., 0].mean(), rtol=1e-9)
    assert not np.allclose(res.returns[..., 0], res.returns[..., -1]), "trajectories differ: the checks can fail"
    curve = [summary[f"eval_test/return_ep{k:02d}"] for k in range(1, 5)]
    np.testing.assert_allclose(curve, res.returns.mean(axis=(0, 1)), rtol=1e-9)
    assert "eval_test/return_ep05" not in summary and "eval_test/return_ep00" not in summary
    js = res.to_json()
    np.testing.assert_allclose(np.array(js["returns"]), res.returns)
    np.testing.assert_array_equal(np.array(js["success"]), res.success)
    assert res.success[0].all() and not res.success[1].any()
    np.testing.assert_allclose(summary["eval_test/success_last"], 0.5)


def test_eval_reward_and_context_reward_are_not_swapped(monkeypatch):
    """Dense and sparse rewards differ on every step here, so swapping the two kinds changes the numbers."""
    fam = PointRobot(horizon=4, success_radius=0.2)
    cfg = EvalConfig(num_evals=1, num_steps_per_eval=8, num_exp_traj_eval=1, deterministic=True)
    agent = StubAgent()
    rng = RolloutRng(np.random.default_rng(1), torch.Generator().manual_seed(1))
    res = evaluate_mod.adapt_online(fam, fam.make_env(1), agent, np.array([[1.0, 0.0]]), cfg, "dense", "sparse", rng)
    # the goal (1, 0) is never within 0.2 of the path to (0.3, 0.3): sparse return 0, dense context < 0
    np.testing.assert_array_equal(res.returns, 0.0)
    (_, rew, nxt, _) = agent.beliefs[0].observed[0]
    np.testing.assert_allclose(rew, -np.linalg.norm(nxt - np.array([1.0, 0.0]), axis=-1), rtol=1e-6)


def test_train_and_test_sets_and_their_summary(monkeypatch):
    """Test tasks as given; train tasks drawn with replacement from rng.env before any rollout; reported apart."""
    from metarelabel.envs.base import TaskSplit

    fam = PointRobot(horizon=3)
    split = TaskSplit(
        train=np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]), test=np.array([[0.6, 0.8], [0.8, 0.6], [0.0, 1.0]])
    )
    cfg = EvalConfig(num_evals=1, num_steps_per_eval=6, num_exp_traj_eval=1, n_train_tasks=4)
    seen: list[np.ndarray] = []
    real = evaluate_mod.adapt_online

    def recording(family, env, agent, tasks, cfg_, context_reward, eval_reward, rng):
        seen.append(tasks.copy())
        assert env.n == len(tasks) * cfg_.num_evals
        return real(family, env, agent, tasks, cfg_, context_reward, eval_reward, rng)

    monkeypatch.setattr(evaluate_mod, "adapt_online", recording)
    rng = RolloutRng(np.random.default_rng(7), torch.Generator().manual_seed(0))
    res = evaluate_mod.evaluate_train_test(fam, fam.make_env, StubAgent(), split, cfg, "dense", "dense", rng)
    train_ids = np.random.default_rng(7).integers(0, 3, size=4)
    np.testing.assert_array_equal(seen[0], split.test)
    np.testing.assert_array_equal(seen[1], split.train[train_ids])
    assert list(res) == ["test", "train"] and res["train"].returns.shape == (4, 1, 2)
    row = evaluate_mod.summarize(res)
    for name in ("test", "train"):
        np.testing.assert_allclose(row[f"AverageReturn_all_{name}_tasks"], res[name].returns[..., -1].mean())
        np.testing.assert_allclose(row[f"eval_{name}/return_ep02"], res[name].returns[..., 1].mean())
    default = EvalConfig(num_evals=1, num_steps_per_eval=3, num_exp_traj_eval=1)
    seen.clear()
    evaluate_mod.evaluate_train_test(fam, fam.make_env, StubAgent(), split, default, "dense", "dense", rng)
    assert len(seen[1]) == len(split.test), "without n_train_tasks, as many train tasks as test tasks"
