"""Oracle tests of meta-training collection: how many transitions each phase stores in which buffer, and which
trajectories act with the prior and which with the posterior (latents recorded through marker beliefs)."""

from __future__ import annotations

import importlib
import math

import numpy as np
import torch

import metarelabel.collect as collect_mod
from metarelabel import apply_overrides, make_config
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

    def recording(env, agent, tasks, z, horizon, rng, deterministic=False):
        played.append((tasks.copy(), z[:, 0].numpy().copy()))
        return real(env, agent, tasks, z, horizon, rng, deterministic)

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
