"""Oracle tests of meta-training collection: how many transitions each phase stores in which buffer, and which
trajectories act with the prior and which with the posterior (latents recorded through marker beliefs)."""

from __future__ import annotations

import importlib
import math

import numpy as np
import torch

import metarelabel.collect as collect_mod
from metarelabel import apply_overrides, make_config
from metarelabel.agents.base import Action
from metarelabel.envs.base import StepResult
from metarelabel.train import Trainer
from tests.test_config_cli import TINY

train_mod = importlib.import_module("metarelabel.train")  # the package exports a function named train
PRIOR, POSTERIOR = -1.0, 5.0


class Marker:
    def __init__(self, n: int, latent: int, value: float) -> None:
        self.z = torch.full((n, latent), value)

    def sample(self, generator=None) -> torch.Tensor:
        return self.z.clone()


def trainer(monkeypatch, **steps: int) -> tuple[Trainer, list[tuple[np.ndarray, np.ndarray]], list[np.ndarray]]:
    over = {**TINY, "device": "cpu", "env.n_train_tasks": "5", "collect.num_tasks_sample": "2"}
    over.update({f"collect.{k}": str(v) for k, v in steps.items()})
    tr = Trainer.create(apply_overrides(make_config("point-robot", preset="fast"), over))
    lat = tr.agent.latent_dim
    inferred: list[np.ndarray] = []

    def infer(ctx):
        inferred.append(ctx.obs.shape[:2])
        return Marker(ctx.obs.shape[0], lat, POSTERIOR)

    monkeypatch.setattr(tr.agent, "prior", lambda n: Marker(n, lat, PRIOR))
    monkeypatch.setattr(tr.agent, "infer", infer)
    played: list[tuple[np.ndarray, np.ndarray]] = []
    real = collect_mod.rollout

    def recording(env, agent, tasks, z, horizon, rng, deterministic=False, **kw):
        played.append((tasks.copy(), z[:, 0].numpy().copy()))
        return real(env, agent, tasks, z, horizon, rng, deterministic, **kw)

    monkeypatch.setattr(train_mod, "rollout", recording)
    return tr, played, inferred


def test_each_phase_stores_whole_trajectories_in_the_right_buffers(monkeypatch):
    steps = {
        "num_initial_steps": 30,
        "num_steps_prior": 25,
        "num_steps_posterior": 45,
        "num_extra_rl_steps_posterior": 10,
    }
    tr, played, inferred = trainer(monkeypatch, **steps)
    h = tr.family.horizon
    n_traj = {k: math.ceil(v / h) for k, v in steps.items()}  # no early termination: ceil(n / horizon) each
    tr.collect_iteration()
    sampled = np.flatnonzero(tr.enc_buffer.sizes != n_traj["num_initial_steps"] * h)
    assert sampled.size == 2
    init = n_traj["num_initial_steps"] * h
    per_task = (n_traj["num_steps_prior"] + n_traj["num_steps_posterior"] + n_traj["num_extra_rl_steps_posterior"]) * h
    want_rl = np.full(5, init)
    want_rl[sampled] += per_task
    np.testing.assert_array_equal(tr.rl_buffer.sizes, want_rl)
    # the encoder buffer of a sampled task is cleared and then holds the prior and posterior phases only
    want_enc = np.full(5, init)
    want_enc[sampled] = (n_traj["num_steps_prior"] + n_traj["num_steps_posterior"]) * h
    np.testing.assert_array_equal(tr.enc_buffer.sizes, want_enc)
    assert tr.env_steps == want_rl.sum()
    # every stored episode ends with a horizon cut (truncated, not terminated) on its last step only
    slots = np.arange(int(tr.rl_buffer.sizes.max()))[None, :]
    for t in range(5):
        n = int(tr.rl_buffer.sizes[t])
        trunc = tr.rl_buffer.gather_field("truncated", np.array([t]), slots[:, :n])[0]
        np.testing.assert_array_equal(trunc, (np.arange(n) % h) == h - 1)
        assert not tr.rl_buffer.gather_field("terminated", np.array([t]), slots[:, :n]).any()

    # latents per trajectory, phase by phase: initial (all 5 tasks) and prior phases act with the prior; the
    # posterior and extra phases start from the prior, then use the posterior inferred from the encoder buffer
    zs = [z for _, z in played]
    sizes = [len(z) for z in zs]
    n_i, n_p, n_q, n_e = (n_traj[k] for k in steps)
    assert sizes == [5] * n_i + [2] * (n_p + n_q + n_e)
    kinds = [float(z[0]) for z in zs]
    assert all((z == z[0]).all() for z in zs)
    assert kinds == [PRIOR] * (n_i + n_p) + [PRIOR] + [POSTERIOR] * (n_q - 1) + [PRIOR] + [POSTERIOR] * (n_e - 1)
    # one inference per posterior trajectory after the first, each from embedding_batch_size context rows
    assert [tuple(s) for s in inferred] == [(2, tr.cfg.collect.embedding_batch_size)] * (n_q + n_e)
    # the tasks played are the sampled train tasks
    for tasks, _ in played[n_i:]:
        np.testing.assert_array_equal(tasks, tr.split.train[sampled])


def test_later_iterations_collect_no_initial_pool_and_clear_only_the_sampled_encoder_rows(monkeypatch):
    tr, played, _ = trainer(
        monkeypatch, num_initial_steps=20, num_steps_prior=20, num_steps_posterior=0, num_extra_rl_steps_posterior=0
    )
    h = tr.family.horizon
    tr.collect_iteration()
    enc0, rl0 = tr.enc_buffer.sizes.copy(), tr.rl_buffer.sizes.copy()
    tr.iteration = 1
    n_before = len(played)
    tr.collect_iteration()
    assert len(played) - n_before == math.ceil(20 / h)
    grew = tr.rl_buffer.sizes - rl0
    assert sorted(grew.tolist()) == [0, 0, 0, 20, 20]
    hit = grew > 0
    np.testing.assert_array_equal(tr.enc_buffer.sizes[hit], 20)  # cleared, then this round only
    np.testing.assert_array_equal(tr.enc_buffer.sizes[~hit], enc0[~hit])


class StraightAgent:
    """Always pushes +x at full speed."""

    action_dim, latent_dim = 2, 1
    device = torch.device("cpu")

    def act(self, obs, z, deterministic=False, generator=None):
        a = torch.zeros(obs.shape[0], 2)
        a[:, 0] = 1.0
        return Action(a, torch.full((obs.shape[0],), -0.5), a * 2)


def test_rollout_marks_a_horizon_cut_as_truncation_and_stores_what_was_played():
    from metarelabel.collect import RolloutRng, rollout
    from metarelabel.envs.point_robot import PointRobot

    fam = PointRobot(horizon=20)
    env = fam.make_env(2)
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    rng = RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    eps = rollout(env, StraightAgent(), tasks, torch.zeros(2, 1), 3, rng)  # cut at 3 of the family's 20 steps
    np.testing.assert_array_equal(eps.truncated, [[False, False, True]] * 2)
    assert not eps.terminated.any() and eps.valid.all()
    x = fam.max_action * np.arange(4)
    np.testing.assert_allclose(eps.obs[0, :, 0], x[:3], rtol=1e-6)
    np.testing.assert_allclose(eps.next_obs[0, :, 0], x[1:], rtol=1e-6)
    pos = np.stack([x[1:], np.zeros(3)], -1)
    for i in range(2):
        np.testing.assert_allclose(eps.rewards["dense"][i], -np.linalg.norm(pos - tasks[i], axis=-1), rtol=1e-6)
    np.testing.assert_array_equal(eps.log_prob, -0.5)
    np.testing.assert_array_equal(eps.pre_tanh[..., 0], 2.0)


class ScriptedEnv:
    """Two slots, observation ``[t, slot]``. Slot 0 terminates (and the env also reports a truncation) at step 1
    and keeps reporting terminated, as envs do; slot 1 runs to the horizon. Rewards are float64 on purpose."""

    n = 2

    def reset(self, tasks, rng):
        self.t = 0
        return np.array([[0.0, 0.0], [0.0, 1.0]], np.float32)

    def step(self, action):
        self.t += 1
        t = self.t
        return StepResult(
            next_obs=np.array([[t, 0.0], [t, 1.0]], np.float32),
            rewards={"dense": np.array([10.0 * t, 10.0 * t + 1]), "sparse": np.array([-1.0 * t, -2.0 * t])},
            terminated=np.array([t >= 2, False]),
            truncated=np.array([t == 2, False]),
            success=np.array([t == 3, t == 3]),
        )


class RecordingAgent:
    """Acts with a = 0.1 * t per slot and records what ``rollout`` passes to ``act`` and ``advance``."""

    action_dim = 1
    device = torch.device("cpu")

    def __init__(self) -> None:
        self.acts: list[tuple] = []
        self.advances: list[tuple] = []

    def act(self, obs, z, deterministic=False, generator=None):
        self.acts.append((obs.clone(), z.clone(), deterministic, generator))
        a = 0.1 * obs[:, :1] + z[:, :1]
        return Action(action=a, log_prob=-obs[:, 0], pre_tanh=2 * a)

    def advance(self, z, obs, action, reward):
        self.advances.append((obs.clone(), action.clone(), reward.clone()))
        return z + 1.0


def test_rollout_records_flags_masks_and_what_it_hands_the_agent():
    env, agent = ScriptedEnv(), RecordingAgent()
    rng = collect_mod.RolloutRng(np.random.default_rng(0), torch.Generator().manual_seed(0))
    z0 = torch.zeros(2, 1)
    ep = collect_mod.rollout(env, agent, np.zeros((2, 1)), z0, 4, rng, context_reward="sparse")
    # acting: sampled by default, with the rollout's own generator, z advanced after each step
    assert [a[2] for a in agent.acts] == [False] * 4 and all(a[3] is rng.torch for a in agent.acts)
    for t, (obs, z, _, _) in enumerate(agent.acts):
        np.testing.assert_array_equal(obs.numpy(), [[t, 0], [t, 1]])
        np.testing.assert_array_equal(z.numpy(), np.full((2, 1), float(t)))
    for t, (obs, action, reward) in enumerate(agent.advances):
        np.testing.assert_array_equal(obs.numpy(), [[t, 0], [t, 1]])
        np.testing.assert_allclose(action.numpy(), 0.1 * t + t * np.ones((2, 1)), rtol=1e-6)
        assert reward.dtype == torch.float32
        np.testing.assert_array_equal(reward.numpy(), [-(t + 1.0), -2.0 * (t + 1)])
    # slot 0 ends at step 1 (terminated; the env's truncation flag is kept), slot 1 is cut by the horizon
    np.testing.assert_array_equal(ep.valid, [[1, 1, 0, 0], [1, 1, 1, 1]])
    np.testing.assert_array_equal(ep.terminated, [[0, 1, 0, 0], [0, 0, 0, 0]])
    np.testing.assert_array_equal(ep.truncated, [[0, 1, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(ep.success, [[0, 0, 0, 0], [0, 0, 1, 0]])
    np.testing.assert_array_equal(ep.rewards["dense"], [[10, 20, 0, 0], [11, 21, 31, 41]])
    np.testing.assert_array_equal(ep.rewards["sparse"], [[-1, -2, 0, 0], [-2, -4, -6, -8]])
    np.testing.assert_array_equal(ep.log_prob, [[0, -1, -2, -3], [0, -1, -2, -3]])
    for name in ("obs", "next_obs", "action", "pre_tanh", "log_prob"):
        assert getattr(ep, name).dtype == np.float32, name
    assert all(r.dtype == np.float32 for r in ep.rewards.values())
    assert all(getattr(ep, f).dtype == np.bool_ for f in ("terminated", "truncated", "success", "valid"))
    # deterministic acting is passed through
    det = RecordingAgent()
    collect_mod.rollout(ScriptedEnv(), det, np.zeros((2, 1)), z0, 2, rng, deterministic=True)
    assert [a[2] for a in det.acts] == [True, True] and det.advances == []
