"""HFR, HIPI and random relabeling: oracle tests against hand computations, and a smoke run of the data flow."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes
from metarelabel.envs.point_robot import PointRobot
from metarelabel.relabel.hfr import HFRConfig, HindsightForesightRelabeling, log_partition, task_distribution
from metarelabel.relabel.hipi import HIPIConfig, HIPIRelabeling, split_by_task, transition_distribution
from metarelabel.relabel.random_task import relabel_episodes
from metarelabel.train import Trainer
from tests.test_config_cli import TINY


class _Belief:
    def __init__(self, z: torch.Tensor) -> None:
        self.z = z

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.z


class _Online:
    """z = sum of the valid context rewards (a 1-d latent)."""

    def __init__(self) -> None:
        self.z: torch.Tensor | None = None

    def observe(self, context, valid) -> None:
        self.z = (context.reward * valid).sum(1, keepdim=True)

    def current(self) -> _Belief:
        assert self.z is not None
        return _Belief(self.z)


class _QF(torch.nn.Module):
    """Q1 = 2 z + sum(obs) + 3 a_0, Q2 = Q1 + 1 (so min = Q1); input [M, obs 2 + act 2 + z 1]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q1 = 2 * x[:, 4] + x[:, 0] + x[:, 1] + 3 * x[:, 2]
        return torch.stack([q1, q1 + 1])[..., None]


class _FirstColumn(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., :1]


class FakeAgent:
    """Known value functions: a = 0, Q as :class:`_QF`, infer: z = mean context reward."""

    def __init__(self) -> None:
        self.qf = _QF()
        self.target_vf = _FirstColumn()  # V_target(s', z) = s'_x
        self.cfg = SimpleNamespace(reward_scale=1.0, discount=0.9)
        self.device = torch.device("cpu")

    def act(self, obs, z, deterministic=False, generator=None):
        return SimpleNamespace(action=torch.zeros(obs.shape[0], 2))

    def online_belief(self, n: int) -> _Online:
        return _Online()

    def infer(self, context) -> _Belief:
        return _Belief(context.reward.mean(1, keepdim=True))


def _episodes(next_obs: np.ndarray, obs0: np.ndarray | None = None, n_valid: int | None = None) -> Episodes:
    """Episodes with the given next states ``[n, L, 2]``; obs = previous next state (``obs0`` at step 0)."""
    n, length, _ = next_obs.shape
    obs = np.concatenate([np.zeros((n, 1, 2)) if obs0 is None else obs0[:, None], next_obs[:, :-1]], 1)
    valid = np.zeros((n, length), bool)
    valid[:, : n_valid or length] = True
    z = np.zeros((n, length), np.float32)
    return Episodes(
        obs=obs.astype(np.float32),
        action=np.zeros((n, length, 2), np.float32),
        pre_tanh=np.zeros((n, length, 2), np.float32),
        rewards={"dense": z.copy(), "sparse": z.copy()},
        next_obs=next_obs.astype(np.float32),
        terminated=np.zeros((n, length), bool),
        truncated=np.zeros((n, length), bool),
        log_prob=z.copy(),
        success=np.zeros((n, length), bool),
        valid=valid,
    )


def _context(tasks: np.ndarray, **cfg_kw):
    tr = Trainer.create(apply_overrides(make_config("point-robot", algo="hfr"), {**TINY, "device": "cpu"}))
    fam = PointRobot()
    rl = TaskReplay(len(tasks), 100, 2, 2, fam.reward_kinds)
    ctx = dataclasses.replace(
        tr.relabeler.ctx, family=fam, train_tasks=tasks, rl=rl, encoder=rl, agent=FakeAgent(), context_reward="dense"
    )
    return ctx, rl


def test_hfr_q_utility_of_a_hand_made_path_and_its_softmax():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    # start states: task 0's stored episodes start at (0.5, 0) and (0.1, 0.1); task 1's at (0, 0.2)
    starts = np.array([[0.5, 0.0], [0.1, 0.1], [0.0, 0.2]])
    rl.add(np.array([0, 0, 1]), relabel_episodes(ctx, _episodes(starts[:, None] + 0.1, obs0=starts), tasks[[0, 0, 1]]))
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=256), ctx)
    path = _episodes(np.array([[[0.3, 0.0], [0.6, 0.0], [0.9, 0.0], [5.0, 5.0]]]), n_valid=3)
    cands, u = hfr.scores(path)
    assert list(cands) == [0, 1]
    # z_k = sum of the path's dense rewards under task k (3 valid steps): -sum ||s' - g_k||
    pts = np.array([[0.3, 0.0], [0.6, 0.0], [0.9, 0.0]])
    z = [-np.linalg.norm(pts - g, axis=1).sum() for g in tasks]
    # U_k = mean over task k's start states of Q1 = 2 z_k + sum(s0); task 0 draws its two starts uniformly
    s0_mean = [np.mean([0.5, 0.2]), 0.2]
    want = np.array([2 * z[0] + s0_mean[0], 2 * z[1] + s0_mean[1]])
    np.testing.assert_allclose(u[0, 1], want[1], rtol=1e-5)
    assert abs(u[0, 0] - want[0]) < 0.05  # 256 draws of two equally likely starts 0.3 apart
    log_z = np.array([0.7, -0.4])
    e = np.exp(want - log_z)
    np.testing.assert_allclose(task_distribution(want[None], log_z)[0], e / e.sum(), rtol=1e-12)
    hfr.log_z[:] = log_z
    hfr.cfg = dataclasses.replace(hfr.cfg, use_softmax=False)
    rows, moved = hfr.assign(np.array([1]), path)
    assert rows.tolist() == [int(np.argmax(want - log_z))]
    g = tasks[rows[0]]
    np.testing.assert_allclose(moved.rewards["dense"][0, :3], -np.linalg.norm(pts - g, axis=1), rtol=1e-6)
    assert moved.rewards["dense"][0, 3] == 0  # padding stays zero


def test_hfr_bellman_utility_by_hand():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    # one stored transition per task: s = (0.2, 0), s' = (0.3, 0); its own reward
    eps = _episodes(np.array([[[0.3, 0.0]], [[0.3, 0.0]]]), obs0=np.array([[0.2, 0.0], [0.2, 0.0]]))
    eps.terminated[1, 0] = True  # task 1's transition is terminal: no bootstrap
    rl.add(np.array([0, 1]), relabel_episodes(ctx, eps, tasks))
    ctx = dataclasses.replace(ctx, rl_reward="dense")
    hfr = HindsightForesightRelabeling(HFRConfig(utility="hfr-bellman", utility_batch_size=4), ctx)
    z = torch.tensor([[[0.5], [-1.0]]])
    u = hfr.utility(z, np.array([0, 1])).numpy()
    for k in range(2):
        r = -np.linalg.norm(np.array([0.3, 0.0]) - tasks[k])
        # V_target(s', z) = s'_x = 0.3; Q1 = 2 z + 0.2, Q2 = Q1 + 1
        y = r + (0.9 * 0.3 if k == 0 else 0.0)
        q1 = 2 * z[0, k, 0].item() + 0.2
        np.testing.assert_allclose(u[0, k], -((q1 - y) ** 2 + (q1 + 1 - y) ** 2), rtol=1e-5)


def test_partition_estimate_and_its_one_iteration_lag():
    u = np.array([[0.0, 1.0, -2.0], [3.0, 3.0, 3.0]])
    np.testing.assert_allclose(log_partition(u), np.log(np.exp(u).mean(1)), rtol=1e-12)
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=8, log_z_samples=5), ctx)
    # task k's own path stays at (k, 1 - k): its dense reward is a constant c_k per step
    own = _episodes(np.array([[[1.0, 1.0]] * 3, [[0.0, 0.0]] * 3]), obs0=np.array([[0.0, 0.0], [0.0, 0.0]]))
    own = relabel_episodes(ctx, own, tasks)
    rl.add(np.array([0, 1]), own)
    hfr.route(np.array([0, 1]), own, iteration=0, phase="initial")
    c = own.rewards["dense"][:, 0]
    assert (hfr.log_z == 0).all()  # iteration 0's paths are relabelled with log Z = 0
    hfr.sample(np.array([0, 1]), np.random.default_rng(0), iteration=0)
    # z = mean context reward = c_k; every sample of task k: Q1 at its start state (0, 0) = 2 c_k
    np.testing.assert_allclose(hfr.log_z, 2 * c, rtol=1e-5)
    before = hfr.log_z.copy()
    hfr.sample(np.array([0, 1]), np.random.default_rng(0), iteration=0)  # once per iteration
    np.testing.assert_array_equal(hfr.log_z, before)


def test_hipi_per_transition_distribution_by_hand():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(2, 4, 3))
    valid = np.array([[True, True, True, False], [True, True, True, True]])
    got = transition_distribution(q, valid)
    for p in range(2):
        n_valid = valid[p].sum()
        for t in range(n_valid):
            logits = [q[p, t, k] - np.log(sum(np.exp(q[p, s, k]) for s in range(n_valid))) for k in range(3)]
            e = np.exp(np.array(logits) - max(logits))
            np.testing.assert_allclose(got[p, t], e / e.sum(), rtol=1e-10)


def test_hipi_scores_and_split_by_task():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, rl = _context(tasks)
    hipi = HIPIRelabeling(HIPIConfig(), ctx)
    own = _episodes(np.array([[[1.0, 1.0]] * 2, [[0.0, 0.0]] * 2, [[2.0, 2.0]] * 2]))
    hipi.route(np.arange(3), relabel_episodes(ctx, own, tasks), iteration=0, phase="initial")
    path = _episodes(np.array([[[0.1, 0.2], [0.3, 0.0], [0.0, 0.0]]]), n_valid=2)
    cands, q = hipi.scores(path)
    assert list(cands) == [0, 1, 2]
    for k in range(3):  # z_k = task k's (constant) own dense reward, the fake encoder's mean
        zk = -np.linalg.norm(own.next_obs[k, 0] - tasks[k])
        np.testing.assert_allclose(q[0, :2, k], 2 * zk + path.obs[0, :2].sum(-1), rtol=1e-5)
    dest = np.array([[2, 0, 1, 2], [1, 1, 0, 0]])
    eps = _episodes(np.arange(16, dtype=float).reshape(2, 4, 2), n_valid=3)
    src, k, pieces = split_by_task(eps, dest, 3)
    # valid steps 0-2: path 0 -> tasks 2, 0, 1; path 1 -> tasks 1, 1, 0 (step 3 is padding)
    assert src.tolist() == [0, 0, 0, 1, 1] and k.tolist() == [0, 1, 2, 0, 1]
    np.testing.assert_array_equal(pieces.lengths, [1, 1, 1, 1, 2])
    np.testing.assert_array_equal(pieces.next_obs[0, 0], eps.next_obs[0, 1])
    np.testing.assert_array_equal(pieces.next_obs[4, :2], eps.next_obs[1, :2])  # path 1's steps 0, 1 in order
    assert pieces.truncated[np.arange(5), pieces.lengths - 1].all() and not pieces.valid[4, 2:].any()


def test_collection_time_relabeling_smoke():
    """A short run of each: stored rewards are the family's reward under the buffer's own task, and the sampler
    buffer holds only the collected (original) paths."""
    for algo in ("hfr", "hipi", "random-relabel"):
        cfg = apply_overrides(make_config("point-robot-far", algo=algo), {**TINY, "device": "cpu"})
        tr = Trainer.create(cfg)
        for it in range(2):
            tr.iteration = it
            tr.collect_iteration()
            tr.train_steps(3)
        info = tr.loss_means(3)
        assert 0 < info["relabel/path_fraction"] < 1, algo
        for buf in (tr.rl_buffer, tr.relabeler.sampler):
            d = buf.state_dict()
            for t in range(len(tr.split.train)):
                n = buf.sizes[t]
                want = tr.family.reward(
                    tr.split.train[t], d["obs"][t, :n], d["action"][t, :n], d["next_obs"][t, :n], "sparse"
                )
                np.testing.assert_allclose(d["reward/sparse"][t, :n], want, atol=1e-6, err_msg=algo)
        sampler_steps = tr.relabeler.sampler.total_steps_added
        assert sampler_steps < tr.rl_buffer.total_steps_added  # the extra RL steps are not in the sampler buffer


def test_a_task_whose_paths_all_moved_keeps_its_encoder_data():
    """With every path relabelled, a collected task may receive none of its own: its encoder buffer is cleared only
    at its first write of the round (HFR's code), so it keeps its last data and PEARL's context draw still works."""
    cfg = apply_overrides(
        make_config("point-robot-far", algo="random-relabel"),
        {**TINY, "device": "cpu", "relabel.relabel_prob": "1", "env.n_train_tasks": "12"},
    )
    tr = Trainer.create(cfg)
    tr.collect_iteration()  # the initial pool: every task has data
    for it in range(1, 4):
        tr.iteration = it
        before = tr.enc_buffer.state_dict()["count"].copy()
        tr.collect_iteration()
        written = tr.enc_written
        assert (tr.enc_buffer.sizes > 0).all()
        np.testing.assert_array_equal(tr.enc_buffer.state_dict()["count"][~written], before[~written])
        tr.relabeler.sample(np.arange(12), np.random.default_rng(it), it)  # every task can be sampled


def test_sample_rows_draws_each_task_with_its_probability():
    from metarelabel.relabel.hfr import sample_rows

    prob = np.tile([0.2, 0.5, 0.3], (20000, 1))
    pick = sample_rows(prob, np.random.default_rng(0))
    freq = np.bincount(pick, minlength=3) / len(pick)
    np.testing.assert_allclose(freq, [0.2, 0.5, 0.3], atol=0.015)  # > 4 standard errors


def test_random_relabel_routes_every_path_at_prob_one_none_at_zero_and_clears_each_round():
    from metarelabel.relabel.random_task import CollectionRelabelConfig, RandomRelabeling

    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ctx, _ = _context(tasks)
    ids = np.arange(4).repeat(3)  # three paths per task, each at a distinct place
    eps = _episodes(np.random.default_rng(0).normal(size=(12, 3, 2)), n_valid=2)
    always = RandomRelabeling(CollectionRelabelConfig(relabel_prob=1.0), ctx)
    always.route(ids, eps, iteration=0, phase="initial")
    assert always.sampler.sizes.tolist() == [6, 6, 6, 6]  # valid steps of the initial pool
    rows, moved = always.route(ids, eps, iteration=1, phase="posterior")
    assert always.sampler.sizes.tolist() == [6, 6, 6, 6]  # the round's first write cleared the initial pool
    assert len(rows) == 12 and (rows != ids).any()
    want = relabel_episodes(ctx, eps, tasks[rows])  # rewards of the task each path went to
    np.testing.assert_array_equal(moved.rewards["dense"], want.rewards["dense"])
    assert not np.array_equal(moved.rewards["dense"], relabel_episodes(ctx, eps, tasks[ids]).rewards["dense"])
    never = RandomRelabeling(CollectionRelabelConfig(relabel_prob=0.0), ctx)
    assert never.route(ids, eps, iteration=1, phase="posterior") is None


def test_hipi_distribution_is_stable_far_from_zero_and_computed_in_float64():
    """Scores of very different scales across tasks (task 0 near -1000) and across steps (step 0 near -800 for
    every task): log-sum-exp over time per task and the softmax over tasks per step, each by hand with its own
    maximum; float32 scores are computed in float64."""

    def by_hand(q, valid):
        out = np.full(q.shape, 1.0 / q.shape[-1])
        for p in range(q.shape[0]):
            ts = np.flatnonzero(valid[p])
            for t in ts:
                logits = np.array([q[p, t, k] - np.logaddexp.reduce(q[p, ts, k]) for k in range(q.shape[-1])])
                e = np.exp(logits - logits.max())
                out[p, t] = e / e.sum()
        return out

    valid = np.array([[True, True, True, False]])
    per_task = np.array([[[-1000.0, 0.0], [-999.0, 1.0], [-1001.0, -0.5], [0.0, 0.0]]])
    per_step = np.array([[[-800.0, -800.5], [0.0, 0.3], [0.2, 0.0], [0.0, 0.0]]])
    for q in (per_task, per_step):
        got = transition_distribution(q, valid)
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, by_hand(q, valid), rtol=1e-9, atol=1e-12)
    q32 = np.random.default_rng(4).normal(size=(2, 3, 3)).astype(np.float32)
    ok = np.ones((2, 3), bool)
    got = transition_distribution(q32, ok)
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, by_hand(q32.astype(np.float64), ok), rtol=1e-12)


def test_split_by_task_keeps_time_order_flags_and_reward_kinds():
    """A 40-step path whose steps go to tasks in a scrambled pattern: each piece holds its steps in time order;
    only a piece's last step is marked truncated (unless it terminated), a step that was both terminated and
    truncated keeps both, and every reward kind comes back as float32 zeros."""
    length = 40
    eps = _episodes(np.arange(2 * length * 2, dtype=float).reshape(2, length, 2), n_valid=length)
    eps.terminated[1, length - 1] = True
    eps.truncated[1, length - 1] = True
    dest = np.random.default_rng(0).integers(0, 3, size=(2, length))
    dest[1, length - 1] = 2
    src, k, pieces = split_by_task(eps, dest, 3)
    for i, (p, task) in enumerate(zip(src.tolist(), k.tolist(), strict=True)):
        steps = np.flatnonzero(dest[p] == task)
        n = steps.size
        np.testing.assert_array_equal(pieces.next_obs[i, :n], eps.next_obs[p, steps])
        assert pieces.valid[i].tolist() == [True] * n + [False] * (length - n)
        last_is_terminal = bool(eps.terminated[p, steps[-1]])
        want_trunc = np.zeros(length, bool)
        want_trunc[n - 1] = (not last_is_terminal) or bool(eps.truncated[p, steps[-1]])
        np.testing.assert_array_equal(pieces.truncated[i], want_trunc)
    both = np.flatnonzero((src == 1) & (k == 2))[0]
    assert pieces.terminated[both, pieces.lengths[both] - 1] and pieces.truncated[both, pieces.lengths[both] - 1]
    assert set(pieces.rewards) == {"dense", "sparse"}
    for r in pieces.rewards.values():
        assert r.dtype == np.float32 and r.shape == (src.size, length) and not r.any()


def test_hipi_assign_sends_each_step_to_its_best_task_and_counts_the_own_share():
    """Scores that make task t % 3 (path 0, 6 steps) and (t + 1) % 3 (path 1, 3 steps) certain for step t (every
    task scores high somewhere in each path, so the normalisation over time keeps them apart): the pieces are those
    steps, and the own-task share adds, per path, its own-task steps over its length (2/6 + 1/3 per call); a
    one-step path with its own task as the only candidate adds 1/1."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, _ = _context(tasks)
    hipi = HIPIRelabeling(HIPIConfig(), ctx)
    length = 8
    eps = _episodes(np.arange(2 * length * 2, dtype=float).reshape(2, length, 2))
    eps.valid[0, 6:] = False
    eps.valid[1, 3:] = False
    t = np.arange(length)
    q = np.zeros((2, length, 3))
    q[0, t, t % 3] = 50.0
    q[1, t, (t + 1) % 3] = 50.0
    hipi.scores = lambda episodes: (np.arange(3), q)
    before = hipi.counts[2]
    for _ in range(2):
        rows, pieces = hipi.assign(np.array([0, 1]), eps)
    assert hipi.counts[2] - before == pytest.approx(2 * (2 / 6 + 1 / 3))
    got = sorted((int(r), tuple(pieces.next_obs[i, : pieces.lengths[i], 0].tolist())) for i, r in enumerate(rows))
    want = sorted(
        [(k, tuple(eps.next_obs[0, [s for s in range(6) if s % 3 == k], 0].tolist())) for k in range(3)]
        + [((s + 1) % 3, (float(eps.next_obs[1, s, 0]),)) for s in range(3)]
    )
    assert got == want
    one = _episodes(np.ones((1, length, 2)), n_valid=1)
    hipi.scores = lambda episodes: (np.array([1]), np.zeros((1, length, 1)))
    mid = hipi.counts[2]
    rows, _ = hipi.assign(np.array([1]), one)
    assert rows.tolist() == [1] and hipi.counts[2] - mid == pytest.approx(1.0)
