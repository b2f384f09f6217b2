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
from metarelabel.envs.base import StepResult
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


# ---------------------------------------------------------------------------------------------------------------
# A scripted family whose episodes end early: runs of the same batch need different numbers of trajectories, so
# the masking of runs that already played enough steps, and the context the adapt hook and the belief get, are
# checked against hand-computed values.

SCRIPT_H = 4
SCRIPT_ENDS = np.array([4, 1, 3, 2])  # slot s terminates at step SCRIPT_ENDS[s] (4 = the horizon: never early)


def script_dense(r, t, s):
    """Dense reward of step t (1-based) of trajectory r in slot s."""
    return 100.0 * r + 10.0 * t + s


def script_sparse(r, t, s):
    return -1000.0 - script_dense(r, t, s)


class ScriptedEnv:
    """Observation ``[t, slot, trajectory]``; slot s terminates at step ``ends[s]`` and keeps reporting it; the
    step's success is ``t == 2`` (so a slot that ends at step 1 never succeeds). Rewards as above, float32."""

    def __init__(self, n: int, ends: np.ndarray) -> None:
        self.n, self.ends, self.resets = n, ends, 0

    def _obs(self) -> np.ndarray:
        return np.stack([np.full(self.n, self.t), np.arange(self.n), np.full(self.n, self.r)], -1).astype(np.float32)

    def reset(self, tasks, rng):
        assert tasks.shape == (self.n, 2)
        self.r, self.t = self.resets, 0
        self.resets += 1
        return self._obs()

    def step(self, action):
        self.t += 1
        s = np.arange(self.n)
        return StepResult(
            next_obs=self._obs(),
            rewards={
                "dense": script_dense(self.r, self.t, s).astype(np.float32),
                "sparse": script_sparse(self.r, self.t, s).astype(np.float32),
            },
            terminated=self.t >= self.ends,
            truncated=np.zeros(self.n, bool),
            success=np.full(self.n, self.t == 2),
        )


class ScriptedFamily:
    horizon = SCRIPT_H

    def __init__(self, ends: np.ndarray = SCRIPT_ENDS) -> None:
        self.ends = ends

    def make_env(self, n: int) -> ScriptedEnv:
        return ScriptedEnv(n, self.ends[:n])

    def episode_success(self, step_success, valid):
        return (step_success & valid).any(-1)


class SampledBelief:
    """``sample(generator)`` = base + standard normal noise drawn from ``generator``; records the generator."""

    def __init__(self, base: torch.Tensor, log: list) -> None:
        self.base, self.log = base, log

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        self.log.append(generator)
        return self.base + torch.randn(self.base.shape, generator=generator)


class ScriptAgent(StubAgent):
    """StubAgent that records what ``act`` and ``advance`` are given; ``noisy`` beliefs sample from the generator."""

    action_dim = 1

    def __init__(self, noisy: bool = False) -> None:
        super().__init__()
        self.noisy = noisy
        self.generators: list = []
        self.act_args: list[tuple] = []
        self.advance_rewards: list[np.ndarray] = []

    def prior(self, n: int):
        base = super().prior(n)
        return SampledBelief(base.z, self.generators) if self.noisy else base

    def online_belief(self, n: int):
        belief = super().online_belief(n)
        if self.noisy:
            current = belief.current
            belief.current = lambda: SampledBelief(current().z, self.generators)
        return belief

    def advance(self, z, obs, action, reward):
        self.advance_rewards.append(reward.numpy().copy())
        return z

    def act(self, obs, z, deterministic=False, generator=None) -> Action:
        self.act_args.append((deterministic, generator))
        a = 0.1 * obs[:, :1] + 0.01 * obs[:, 1:2]
        return Action(a, -obs[:, 0] - 0.5 * obs[:, 1], 2 * a)


def record_rollouts(monkeypatch) -> list:
    played: list = []
    real_rollout = evaluate_mod.rollout

    def recording_rollout(*args, **kw):
        eps = real_rollout(*args, **kw)
        played.append((args[3].clone(), eps))
        return eps

    monkeypatch.setattr(evaluate_mod, "rollout", recording_rollout)
    return played


def hand_masks(budget: int):
    """By hand: slot s plays L_s = min(ends, H) steps a trajectory, so ceil(budget / L_s) trajectories."""
    lengths = np.minimum(SCRIPT_ENDS, SCRIPT_H)
    n_traj = -(-budget // lengths)
    k = int(n_traj.max())
    played = np.arange(k)[None, :] < n_traj[:, None]  # [slot, r]
    step_valid = np.arange(SCRIPT_H)[None, :] < lengths[:, None]  # [slot, t]
    return lengths, n_traj, played, step_valid


def test_adapt_hook_once_with_the_exploration_context_and_masks_of_runs_still_playing(monkeypatch):
    budget, n_exp = 5, 3
    lengths, n_traj, played_hand, step_valid = hand_masks(budget)
    np.testing.assert_array_equal(n_traj, [2, 5, 2, 3])  # slots 0 and 2 are done after 2 trajectories, 3 after 3
    fam = ScriptedFamily()
    cfg = EvalConfig(num_evals=2, num_steps_per_eval=budget, num_exp_traj_eval=n_exp, deterministic=True)
    tasks = np.array([[0.0, 1.0], [2.0, 3.0]])
    agent = ScriptAgent()
    played = record_rollouts(monkeypatch)
    calls: list[tuple] = []

    def adapt(ctx, valid):
        calls.append((len(played), ctx, valid))

    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    res = evaluate_mod.adapt_online(fam, fam.make_env(4), agent, tasks, cfg, "sparse", "dense", rng, adapt)

    assert len(played) == 5 and res.returns.shape == (2, 2, 5)
    np.testing.assert_array_equal(res.played.reshape(4, 5), played_hand)
    # returns: the dense (eval) reward summed over the valid steps, float64; NaN where the run was done
    r = np.arange(5)[None, :]
    s = np.arange(4)[:, None]
    L = lengths[:, None]
    want = L * (100.0 * r + s) + 10.0 * L * (L + 1) / 2
    want = np.where(played_hand, want, np.nan)
    assert res.returns.dtype == np.float64
    np.testing.assert_array_equal(res.returns.reshape(4, 5), want)
    # success: step 2 reached (not slot 1, whose episodes end at step 1), only on played trajectories
    np.testing.assert_array_equal(res.success.reshape(4, 5), played_hand & (lengths >= 2)[:, None])

    # the hook: called once, before the first posterior trajectory (after n_exp rollouts)
    assert len(calls) == 1
    k_call, ctx, valid = calls[0]
    assert k_call == n_exp
    exp_eps = [e for _, e in played[:n_exp]]
    for f in ("obs", "action", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh"):
        want_f = np.concatenate([getattr(e, f) for e in exp_eps], 1)
        np.testing.assert_array_equal(getattr(ctx, f).numpy(), want_f, err_msg=f)
        assert getattr(ctx, f).dtype == torch.float32, f
    assert ctx.reward.shape == (4, n_exp * SCRIPT_H)
    t = np.arange(1, SCRIPT_H + 1)[None, :]
    sparse_hand = np.concatenate([np.where(step_valid, script_sparse(q, t, s), 0.0) for q in range(n_exp)], 1)
    np.testing.assert_array_equal(ctx.reward.numpy(), sparse_hand)  # the context reward kind
    # valid [n, n_exp * H]: the step happened AND the run still played that trajectory (slots 0 and 2 are done at
    # trajectory 2, although the env ran their third trajectory to the horizon)
    want_valid = np.concatenate([step_valid & played_hand[:, q : q + 1] for q in range(n_exp)], 1)
    assert valid.dtype == torch.bool and valid.shape == (4, n_exp * SCRIPT_H)
    np.testing.assert_array_equal(valid.numpy(), want_valid)
    assert played[2][1].valid[0].all(), "the env did run slot 0's third trajectory: the mask must come from the run"

    # the belief observes the same masks: trajectories 0-2 before trajectory 3, trajectory 3 before trajectory 4
    belief = agent.beliefs[0]
    assert len(belief.observed) == 4
    for q, (obs, rew, _, v) in enumerate(belief.observed):
        np.testing.assert_array_equal(obs, played[q][1].obs)
        np.testing.assert_array_equal(rew, np.where(step_valid, script_sparse(q, t, s), 0.0), err_msg=f"trajectory {q}")
        np.testing.assert_array_equal(v, step_valid & played_hand[:, q : q + 1], err_msg=f"trajectory {q}")
    # z: the prior for the exploration trajectories, then the number of valid context steps of the run so far
    ctx_steps = np.cumsum(np.where(played_hand, lengths[:, None], 0), 1)  # after trajectory q
    for q, (z, _) in enumerate(played):
        want_z = PRIOR_Z if q < n_exp else ctx_steps[:, q - 1]
        np.testing.assert_array_equal(z.numpy()[:, 0], np.broadcast_to(want_z, 4), err_msg=f"trajectory {q}")
    np.testing.assert_array_equal(ctx_steps[:, n_exp - 1], [8, 3, 6, 6])  # the hand count the z above relies on


@pytest.mark.parametrize("n_exp", [0, 6])
def test_no_adapt_call_without_exploration_context_or_without_a_posterior_trajectory(monkeypatch, n_exp):
    """n_exp = 0: nothing to adapt on before the first trajectory; n_exp = 6 > the 5 trajectories played."""
    fam = ScriptedFamily()
    cfg = EvalConfig(num_evals=2, num_steps_per_eval=5, num_exp_traj_eval=n_exp)
    calls: list = []
    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    res = evaluate_mod.adapt_online(
        fam, fam.make_env(4), ScriptAgent(), np.zeros((2, 2)), cfg, "sparse", "dense", rng, calls.append
    )
    assert res.returns.shape[-1] == 5 and calls == []


@pytest.mark.parametrize("deterministic", [True, False])
def test_deterministic_and_context_reward_reach_the_rollout(deterministic):
    fam = ScriptedFamily(np.array([9]))  # one slot, never terminating early
    cfg = EvalConfig(num_evals=1, num_steps_per_eval=2 * SCRIPT_H, num_exp_traj_eval=1, deterministic=deterministic)
    agent = ScriptAgent()
    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    evaluate_mod.adapt_online(fam, fam.make_env(1), agent, np.zeros((1, 2)), cfg, "sparse", "dense", rng)
    assert len(agent.act_args) == 2 * SCRIPT_H
    assert all(d is deterministic and g is rng.torch for d, g in agent.act_args)
    # advance sees the context (sparse) reward of every step of both trajectories
    want = [script_sparse(r, t, 0) for r in range(2) for t in range(1, SCRIPT_H + 1)]
    np.testing.assert_array_equal(np.concatenate(agent.advance_rewards), np.array(want, np.float32))


def test_prior_and_posterior_latents_are_drawn_from_the_rollout_generator(monkeypatch):
    fam = ScriptedFamily()
    cfg = EvalConfig(num_evals=1, num_steps_per_eval=5, num_exp_traj_eval=2)
    played = record_rollouts(monkeypatch)

    def run(seed: int) -> torch.Tensor:
        played.clear()
        agent = ScriptAgent(noisy=True)
        rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(seed))
        evaluate_mod.adapt_online(fam, fam.make_env(4), agent, np.zeros((4, 2)), cfg, "sparse", "dense", rng)
        assert len(agent.generators) == len(played) == 5 and all(g is rng.torch for g in agent.generators)
        return torch.stack([z for z, _ in played])

    z = run(3)
    # by hand: the stub's act draws nothing, so the latents' noise is the generator's normals, 4 a trajectory
    g = torch.Generator().manual_seed(3)
    noise = torch.stack([torch.randn((4, 1), generator=g) for _ in range(5)])
    lengths, _, played_hand, _ = hand_masks(5)
    ctx_steps = np.cumsum(np.where(played_hand, lengths[:, None], 0), 1)
    base = np.stack([np.full(4, PRIOR_Z), np.full(4, PRIOR_Z)] + [ctx_steps[:, q - 1] for q in range(2, 5)])
    np.testing.assert_allclose(z.numpy(), base[..., None] + noise.numpy(), rtol=1e-6)
    torch.testing.assert_close(run(3), z, rtol=0, atol=0)  # the same stream: the same latents
    assert not torch.allclose(run(4), z)


def test_env_with_the_wrong_number_of_slots_is_refused():
    fam = ScriptedFamily()
    cfg = EvalConfig(num_evals=2, num_steps_per_eval=5)
    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    with pytest.raises(ValueError) as err:
        evaluate_mod.adapt_online(fam, fam.make_env(3), ScriptAgent(), np.zeros((2, 2)), cfg, "sparse", "dense", rng)
    assert str(err.value) == "env has 3 slots, evaluation needs 4"


class DeviceRecorder:
    """Online belief that records the device of everything it is given (tensors on the meta device hold no data)."""

    def __init__(self, n: int, log: list) -> None:
        self.n, self.log = n, log

    def observe(self, context, valid) -> None:
        self.log.append(("observe", context, valid))

    def current(self) -> ConstBelief:
        return ConstBelief(torch.zeros(self.n, 1))


class MetaDeviceAgent(StubAgent):
    """An agent whose device is not the CPU (torch's data-less ``meta`` device), so that every tensor the protocol
    hands it must have been moved there; it acts with CPU zeros, which the rollout reads back."""

    device = torch.device("meta")
    action_dim = 1

    def __init__(self) -> None:
        super().__init__()
        self.log: list = []

    def online_belief(self, n: int) -> DeviceRecorder:
        return DeviceRecorder(n, self.log)

    def act(self, obs, z, deterministic=False, generator=None) -> Action:
        assert obs.device == self.device
        n = obs.shape[0]
        return Action(torch.zeros(n, 1), torch.zeros(n), torch.zeros(n, 1))


def test_context_and_masks_are_handed_over_on_the_agents_device():
    fam = ScriptedFamily()
    cfg = EvalConfig(num_evals=1, num_steps_per_eval=5, num_exp_traj_eval=2)
    agent = MetaDeviceAgent()
    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    evaluate_mod.adapt_online(
        fam,
        fam.make_env(4),
        agent,
        np.zeros((4, 2)),
        cfg,
        "sparse",
        "dense",
        rng,
        lambda ctx, valid: agent.log.append(("adapt", ctx, valid)),
    )
    assert [e[0] for e in agent.log] == ["adapt", "observe", "observe", "observe", "observe"]
    names = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")
    for what, ctx, valid in agent.log:
        assert valid.device == agent.device and valid.dtype == torch.bool, what
        for f in names:
            assert getattr(ctx, f).device == agent.device, (what, f)
    assert agent.log[0][2].shape == (4, 2 * SCRIPT_H) and agent.log[0][1].reward.shape == (4, 2 * SCRIPT_H)
