"""HFR, HIPI and random relabeling: oracle tests against hand computations, and a smoke run of the data flow."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config
from metarelabel.config.schema import ConfigError
from metarelabel.data.replay import TaskReplay
from metarelabel.data.types import Episodes, Transitions
from metarelabel.envs.point_robot import PointRobot
from metarelabel.relabel.hfr import (
    HFRConfig,
    HindsightForesightRelabeling,
    log_partition,
    path_context,
    task_distribution,
)
from metarelabel.relabel.hipi import HIPIConfig, HIPIRelabeling, split_by_task, transition_distribution
from metarelabel.relabel.random_task import (
    CollectionRelabelConfig,
    RandomRelabelConfig,
    RandomRelabeling,
    concat_episodes,
    relabel_episodes,
    take_episodes,
)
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


def _hfr_with_own_paths() -> tuple[HindsightForesightRelabeling, Episodes]:
    """HFR over two tasks, each holding one own path from the initial collection: task k's path stays at
    (k, 1 - k), so its dense reward is a constant c_k per step."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=8, log_z_samples=5), ctx)
    own = _episodes(np.array([[[1.0, 1.0]] * 3, [[0.0, 0.0]] * 3]), obs0=np.array([[0.0, 0.0], [0.0, 0.0]]))
    own = relabel_episodes(ctx, own, tasks)
    rl.add(np.array([0, 1]), own)
    hfr.route(np.array([0, 1]), own, iteration=0, phase="initial")
    return hfr, own


def test_partition_estimate_and_its_one_iteration_lag():
    u = np.array([[0.0, 1.0, -2.0], [3.0, 3.0, 3.0]])
    np.testing.assert_allclose(log_partition(u), np.log(np.exp(u).mean(1)), rtol=1e-12)
    hfr, own = _hfr_with_own_paths()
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
        if algo == "random-relabel":  # HFR's random baseline relabels every path
            assert info["relabel/path_fraction"] == 1.0
        else:  # HFR's and HIPI's coin: about half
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
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ctx, _ = _context(tasks)
    ids = np.arange(4).repeat(3)  # three paths per task, each at a distinct place
    eps = _episodes(np.random.default_rng(0).normal(size=(12, 3, 2)), n_valid=2)
    always = RandomRelabeling(RandomRelabelConfig(relabel_prob=1.0), ctx)
    always.route(ids, eps, iteration=0, phase="initial")
    assert always.sampler.sizes.tolist() == [6, 6, 6, 6]  # valid steps of the initial pool
    rows, moved = always.route(ids, eps, iteration=1, phase="posterior")
    assert always.sampler.sizes.tolist() == [6, 6, 6, 6]  # the round's first write cleared the initial pool
    assert len(rows) == 12 and (rows != ids).any()
    want = relabel_episodes(ctx, eps, tasks[rows])  # rewards of the task each path went to
    np.testing.assert_array_equal(moved.rewards["dense"], want.rewards["dense"])
    assert not np.array_equal(moved.rewards["dense"], relabel_episodes(ctx, eps, tasks[ids]).rewards["dense"])
    never = RandomRelabeling(RandomRelabelConfig(relabel_prob=0.0), ctx)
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


# --------------------------------------------------------------------------------------------- HFR's pieces by hand


def test_value_agent_refuses_an_agent_without_twin_q_and_target_v():
    from metarelabel.relabel.hfr import value_agent

    msg = r"^this strategy reads the agent's twin Q and target V \(a PEARL agent\)$"
    for agent in (None, SimpleNamespace(qf=1, cfg=1), SimpleNamespace(target_vf=1, cfg=1)):
        with pytest.raises(TypeError, match=msg):
            value_agent(SimpleNamespace(agent=agent))
    ok = FakeAgent()
    assert value_agent(SimpleNamespace(agent=ok)) is ok


def test_hfr_config_allows_one_and_refuses_zero_with_the_setting_named():
    HFRConfig(utility_batch_size=1, log_z_samples=1).check()
    for name in ("utility_batch_size", "log_z_samples"):
        with pytest.raises(ConfigError, match=rf"^{name}: must be >= 1, got 0$"):
            HFRConfig(**{name: 0}).check()


def test_log_partition_is_a_stable_log_mean_exp_over_the_last_axis():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(4, 5)) * 3  # columns have different maxima
    np.testing.assert_allclose(log_partition(u), [np.log(np.mean(np.exp(row))) for row in u], rtol=1e-12)
    u3 = rng.normal(size=(2, 3, 4))  # leading axes are kept, the last one is reduced
    want = np.array([[np.log(np.mean(np.exp(u3[i, j]))) for j in range(3)] for i in range(2)])
    np.testing.assert_allclose(log_partition(u3), want, rtol=1e-12)
    # rows far apart: each is shifted by its own maximum (a shared one would underflow the second row to -inf)
    far = np.array([[0.0, 1.0], [-1000.0, -999.0]])
    base = np.log((1 + np.e) / 2)
    np.testing.assert_allclose(log_partition(far), [base, -1000.0 + base], rtol=1e-12)
    # float32 samples are reduced in float64
    u32 = rng.normal(size=(3, 4)).astype(np.float32)
    got = log_partition(u32)
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, np.log(np.exp(u32.astype(np.float64)).mean(1)), rtol=1e-13)


def test_task_distribution_softmax_per_row_is_stable_and_keeps_leading_axes():
    def softmax(x):
        e = np.exp(np.asarray(x, np.float64) - np.max(x))
        return e / e.sum()

    log_z = np.array([0.5, -1.0, 2.0])
    u = np.array([[0.0, 1.0, 2.0], [3.0, -2.0, 0.5]])
    got = task_distribution(u, log_z)
    for p in range(2):
        np.testing.assert_allclose(got[p], softmax(u[p] - log_z), rtol=1e-12)
    # utilities of very different scales per row: each row is shifted by its own maximum
    far = np.array([[1000.0, 1001.0, 999.0], [-1000.0, -1001.0, -999.5], [0.0, 0.1, 0.2]])
    got = task_distribution(far, np.zeros(3))
    assert np.isfinite(got).all()
    for p in range(3):
        np.testing.assert_allclose(got[p], softmax(far[p] - far[p].max()), rtol=1e-12)
    u3 = np.random.default_rng(2).normal(size=(2, 4, 3)) * 2
    got = task_distribution(u3, log_z)
    for i in range(2):
        for p in range(4):
            np.testing.assert_allclose(got[i, p], softmax(u3[i, p] - log_z), rtol=1e-12)


class _FixedUniform:
    """A stand-in generator whose ``random`` returns the given uniforms (one per row)."""

    def __init__(self, values) -> None:
        self.values = np.asarray(values, np.float64)

    def random(self, shape):
        return self.values.reshape(shape)


def test_sample_rows_inverse_cdf_at_the_edges():
    from metarelabel.relabel.hfr import sample_rows

    prob = np.array([[0.0, 1.0], [0.5, 0.5], [0.5, 0.5], [0.25, 0.75], [0.5, 0.5]])
    # u = 0 never picks a zero-probability task; u exactly at a cdf value belongs to the next bucket;
    # u at the top edge (1.0) stays in the last bucket
    got = sample_rows(prob, _FixedUniform([0.0, 0.5, 0.4999, 0.25, 1.0]))
    assert got.tolist() == [1, 1, 0, 1, 1]
    # rows are weights: the uniform is scaled by each row's total (1 + 3 = 4: u = 0.5 -> 2 lies in task 1's bucket)
    got = sample_rows(np.array([[1.0, 3.0], [3.0, 1.0]]), _FixedUniform([0.5, 0.5]))
    assert got.tolist() == [1, 0]


class _NoisyAgent(FakeAgent):
    """FakeAgent whose stochastic action is standard normal noise from ``generator`` (deterministic: 0)."""

    def act(self, obs, z, deterministic=False, generator=None):
        if deterministic:
            return SimpleNamespace(action=torch.zeros(obs.shape[0], 2))
        return SimpleNamespace(action=torch.randn(obs.shape[0], 2, generator=generator))


def test_start_state_utility_uses_a_sampled_action_from_the_given_generator():
    from metarelabel.relabel.hfr import start_state_utility

    p, n, u = 2, 3, 5
    rng = np.random.default_rng(3)
    s0 = torch.as_tensor(rng.normal(size=(n, u, 2)), dtype=torch.float32)
    z = torch.as_tensor(rng.normal(size=(p, n, 1)), dtype=torch.float32)
    torch.manual_seed(123)  # the global stream must not be the one used
    got = start_state_utility(_NoisyAgent(), s0, z, torch.Generator().manual_seed(7)).numpy()
    # a ~ pi(.|s0, z) (REFERENCE: a sampled action, no entropy term): the same draws, rows in (p, n, u) order
    a0 = torch.randn(p * n * u, 2, generator=torch.Generator().manual_seed(7))[:, 0].numpy().reshape(p, n, u)
    s = s0.numpy().sum(-1)
    want = (2 * z.numpy()[..., 0][:, :, None] + s[None] + 3 * a0).mean(-1)  # Q1 = 2 z + sum(s0) + 3 a_0
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


class _QF2(torch.nn.Module):
    """Q1 = 2 z_0 - z_1 + s_x + s_y + 3 a_0, Q2 = Q1 + 1; input [M, obs 2 + act 2 + z 2]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q1 = 2 * x[:, 4] - x[:, 5] + x[:, 0] + x[:, 1] + 3 * x[:, 2]
        return torch.stack([q1, q1 + 1])[..., None]


def test_bellman_utility_with_more_paths_than_one_and_a_two_dimensional_latent():
    from metarelabel.relabel.hfr import bellman_utility

    agent = FakeAgent()
    agent.qf = _QF2()
    p, n, u = 2, 3, 4
    rng = np.random.default_rng(4)
    obs, nxt = rng.normal(size=(n, u, 2)), rng.normal(size=(n, u, 2))
    act, rew = rng.normal(size=(n, u, 2)), rng.normal(size=(n, u))
    term = (rng.random((n, u)) < 0.5).astype(np.float32)
    zero = np.zeros((n, u), np.float32)
    batch = Transitions(
        obs=obs.astype(np.float32),
        action=act.astype(np.float32),
        reward=rew.astype(np.float32),
        next_obs=nxt.astype(np.float32),
        terminated=term,
        truncated=zero,
        log_prob=zero,
        pre_tanh=np.zeros((n, u, 2), np.float32),
    )
    z = rng.normal(size=(p, n, 2))
    got = bellman_utility(agent, batch, torch.as_tensor(z, dtype=torch.float32), torch.device("cpu")).numpy()
    assert got.shape == (p, n)
    for i in range(p):
        for k in range(n):
            q1 = 2 * z[i, k, 0] - z[i, k, 1] + obs[k].sum(-1) + 3 * act[k, :, 0]
            y = rew[k] + (1 - term[k]) * 0.9 * nxt[k, :, 0]  # reward scale 1, V_target(s') = s'_x
            want = -(np.mean((q1 - y) ** 2) + np.mean((q1 + 1 - y) ** 2))
            np.testing.assert_allclose(got[i, k], want, rtol=1e-4)


def test_path_context_recomputes_the_reward_and_carries_every_other_field():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, _ = _context(tasks)
    calls = []

    def reward_fn(t, obs, action, next_obs, kind):
        calls.append(kind)
        return t[..., 0] + 10 * obs[..., 0] + 100 * action[..., 1] + 1000 * next_obs[..., 1]

    ctx = dataclasses.replace(ctx, reward_fn=reward_fn, context_reward="sparse")
    rng = np.random.default_rng(5)
    eps = _episodes(rng.normal(size=(2, 4, 2)), obs0=rng.normal(size=(2, 2)), n_valid=3)
    eps.action[:] = rng.normal(size=eps.action.shape)
    eps.pre_tanh[:] = rng.normal(size=eps.pre_tanh.shape)
    eps.log_prob[:] = rng.normal(size=eps.log_prob.shape)
    eps.terminated[0, 2] = True
    eps.truncated[1, 2] = True
    tr, valid = path_context(ctx, eps, tasks)
    assert calls == ["sparse"]
    for i in range(2):
        for k in range(3):
            row = i * 3 + k
            r = tasks[k, 0] + 10 * eps.obs[i, :, 0] + 100 * eps.action[i, :, 1] + 1000 * eps.next_obs[i, :, 1]
            np.testing.assert_allclose(tr.reward[row], r * eps.valid[i], rtol=1e-5)
            for name in ("obs", "action", "next_obs", "log_prob", "pre_tanh"):
                np.testing.assert_array_equal(getattr(tr, name)[row], getattr(eps, name)[i], err_msg=name)
            np.testing.assert_array_equal(tr.terminated[row], eps.terminated[i].astype(np.float32))
            np.testing.assert_array_equal(tr.truncated[row], eps.truncated[i].astype(np.float32))
            np.testing.assert_array_equal(valid[row], eps.valid[i])


def test_candidates_are_the_tasks_with_a_stored_episode():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, rl = _context(tasks)
    eps = _episodes(np.array([[[0.3, 0.0]], [[0.0, 0.4]]]), obs0=np.array([[0.1, 0.0], [0.0, 0.2]]))
    rl.add(np.array([0, 2]), relabel_episodes(ctx, eps, tasks[[0, 2]]))
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=4), ctx)
    assert hfr.candidates().tolist() == [0, 2]
    cands, u = hfr.scores(_episodes(np.array([[[0.5, 0.5], [0.6, 0.5]]] * 2)))
    assert cands.tolist() == [0, 2] and u.shape == (2, 2)
    # each candidate is scored on its own start state: Q1 = 2 z_k + sum(s0_k) with z_k the path's reward sum
    pts = np.array([[0.5, 0.5], [0.6, 0.5]])
    for j, (k, s0) in enumerate(((0, 0.1), (2, 0.2))):
        zk = -np.linalg.norm(pts - tasks[k], axis=1).sum()
        np.testing.assert_allclose(u[:, j], 2 * zk + s0, rtol=1e-5)


def test_assign_samples_or_takes_the_argmax_and_counts_paths_kept_in_their_task():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, _ = _context(tasks)
    n_paths = 2000
    row = np.array([0.0, np.log(2.0) + 0.3, 0.0])
    eps = _episodes(np.zeros((n_paths, 2, 2)))
    for use_softmax in (True, False):
        hfr = HindsightForesightRelabeling(HFRConfig(use_softmax=use_softmax), ctx)
        hfr.scores = lambda episodes: (np.arange(3), np.tile(row, (episodes.n, 1)))
        hfr.log_z[:] = [0.0, 0.3, 0.0]  # p = (1, 2, 1) / 4
        rows, _ = hfr.assign(np.zeros(n_paths, np.int64), eps)
        freq = np.bincount(rows, minlength=3) / n_paths
        if use_softmax:
            np.testing.assert_allclose(freq, [0.25, 0.5, 0.25], atol=0.045)  # > 4 standard errors
        else:
            assert freq.tolist() == [0.0, 1.0, 0.0]
    # the own-task count adds, per call, the paths whose chosen task is their own (argmax: task 1)
    hfr.counts[2] = 5
    ids = np.array([1, 0, 1, 1])
    for k in range(2):
        hfr.assign(ids, _episodes(np.zeros((4, 2, 2))))
        assert hfr.counts[2] == 5 + 3 * (k + 1)


def test_log_z_is_computed_at_an_iterations_first_sample_reported_and_checkpointed():
    hfr, own = _hfr_with_own_paths()
    want = 2 * own.rewards["dense"][:, 0]  # as in the lag test: log Z_k = Q1 at (0, 0) = 2 c_k
    _, info = hfr.sample(np.array([0, 1]), np.random.default_rng(0), iteration=1)  # a resumed run's first
    np.testing.assert_allclose(hfr.log_z, want, rtol=1e-5)
    assert info["relabel/log_z_mean"] == pytest.approx(want.mean(), rel=1e-5)
    hfr.log_z[:] = [5.0, 7.0]
    _, info = hfr.sample(np.array([0, 1]), np.random.default_rng(0), iteration=1)
    assert hfr.log_z.tolist() == [5.0, 7.0] and info["relabel/log_z_mean"] == 6.0  # not recomputed
    hfr.route(np.array([0, 1, 0, 1]), concat_episodes([own, own]), iteration=1, phase="posterior")
    state = hfr.state_dict()
    hfr.log_z[:] = 0.0
    assert state["log_z"].tolist() == [5.0, 7.0]  # a copy
    fresh = HindsightForesightRelabeling(HFRConfig(), hfr.ctx)
    fresh.load_state_dict(HindsightForesightRelabeling(HFRConfig(), hfr.ctx).state_dict())  # a fresh one's state loads
    assert fresh.log_z.tolist() == [0.0, 0.0] and fresh.log_z_iteration == -1
    fresh.load_state_dict(state)
    state["log_z"][:] = -1.0
    assert fresh.log_z.tolist() == [5.0, 7.0] and fresh.log_z.dtype == np.float64  # a copy too
    assert fresh.log_z_iteration == 1
    np.testing.assert_array_equal(fresh.counts, hfr.counts)
    assert fresh.counts[0] == 4 and fresh.counts_iteration == 1
    np.testing.assert_array_equal(fresh.cleared_at, [1, 1])
    np.testing.assert_array_equal(fresh.sampler.sizes, hfr.sampler.sizes)
    fresh.sample(np.array([0, 1]), np.random.default_rng(0), iteration=1)
    assert fresh.log_z.tolist() == [5.0, 7.0]  # the restored iteration: not recomputed
    fresh.sample(np.array([0, 1]), np.random.default_rng(0), iteration=2)
    np.testing.assert_allclose(fresh.log_z, want, rtol=1e-5)


# --------------------------------------------------------------------------------------------- the shared data flow


def test_collection_relabel_config_names_the_setting():
    for ok in (0.0, 1.0):
        CollectionRelabelConfig(relabel_prob=ok).check()
    with pytest.raises(ConfigError, match=r"^relabel_prob: must be in \[0, 1\], got 1.5$"):
        CollectionRelabelConfig(relabel_prob=1.5).check()


def test_concat_episodes_of_one_part_and_of_two():
    eps = _episodes(np.random.default_rng(6).normal(size=(3, 2, 2)), n_valid=1)
    eps.rewards["dense"][:] = np.arange(6, dtype=np.float32).reshape(3, 2)
    one = concat_episodes([eps])
    two = concat_episodes([eps, eps])
    for f in dataclasses.fields(Episodes):
        a, b, c = getattr(eps, f.name), getattr(one, f.name), getattr(two, f.name)
        if f.name == "rewards":
            assert set(b) == set(c) == set(a)
            for k in a:
                np.testing.assert_array_equal(b[k], a[k])
                np.testing.assert_array_equal(c[k], np.concatenate([a[k], a[k]]))
        else:
            np.testing.assert_array_equal(b, a)
            np.testing.assert_array_equal(c, np.concatenate([a, a]))


def test_relabel_episodes_passes_every_argument_and_masks_padding():
    """A stand-in family whose reward and success read the task, obs, action and next state: every reward kind and
    the success flags are recomputed under the new tasks, zero / False on padded steps."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, _ = _context(tasks)

    def reward_fn(t, obs, action, next_obs, kind):
        return t[..., 0] + 10 * obs[..., 0] + 100 * action[..., 1] + 1000 * next_obs[..., 1] + (kind == "sparse")

    def success(t, obs, action, next_obs):
        return (t[..., 1] + obs[..., 0] + action[..., 0] + next_obs[..., 0]) > 0

    fam = SimpleNamespace(reward_kinds=("dense", "sparse"), success=success)
    ctx = dataclasses.replace(ctx, family=fam, reward_fn=reward_fn)
    rng = np.random.default_rng(7)
    eps = _episodes(rng.normal(size=(2, 5, 2)), obs0=rng.normal(size=(2, 2)), n_valid=4)
    eps.action[:] = rng.normal(size=eps.action.shape)
    eps.success[:] = True  # the collected flags: all replaced
    out = relabel_episodes(ctx, eps, tasks[[1, 0]])
    for i, k in enumerate((1, 0)):
        g = tasks[k]
        base = g[0] + 10 * eps.obs[i, :, 0] + 100 * eps.action[i, :, 1] + 1000 * eps.next_obs[i, :, 1]
        for kind, extra in (("dense", 0.0), ("sparse", 1.0)):
            np.testing.assert_allclose(out.rewards[kind][i], (base + extra) * eps.valid[i], rtol=1e-5)
        want = ((g[1] + eps.obs[i, :, 0] + eps.action[i, :, 0] + eps.next_obs[i, :, 0]) > 0) & eps.valid[i]
        np.testing.assert_array_equal(out.success[i], want)
    assert out.success[:, :4].any() and not out.success[:, :4].all()  # both outcomes occur
    np.testing.assert_array_equal(out.obs, eps.obs)


def test_route_keeps_or_moves_each_path_and_clears_the_sampler_each_round():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ctx, _ = _context(tasks)
    r = RandomRelabeling(RandomRelabelConfig(relabel_prob=0.5), ctx)
    ids = np.arange(4).repeat(3)
    eps = _episodes(np.random.default_rng(8).normal(size=(12, 3, 2)), n_valid=2)
    eps.obs[:, 0, 0] = np.arange(12)  # tells the paths apart
    eps = relabel_episodes(ctx, eps, tasks[ids])
    one = _episodes(np.random.default_rng(9).normal(size=(12, 3, 2)), n_valid=1)
    assert r.route(ids, eps, iteration=0, phase="initial") is None
    assert r.sampler.sizes.tolist() == [6] * 4
    # the first iteration's own collection (same iteration number as the initial pool) starts a new round
    r.route(ids, one, iteration=0, phase="prior")
    assert r.sampler.sizes.tolist() == [3] * 4
    r.route(ids, one, iteration=0, phase="posterior")
    assert r.sampler.sizes.tolist() == [6] * 4
    r.route(ids, one, iteration=0, phase="extra")  # not the sampler's
    assert r.sampler.sizes.tolist() == [6] * 4
    for it in (1, 2):
        r.route(ids, one, iteration=it, phase="prior")
        assert r.sampler.sizes.tolist() == [3] * 4, it  # each iteration's first write clears
        before = r.counts[1]
        rows, out = r.route(ids, eps, iteration=it, phase="posterior")
        m = int(r.counts[1] - before)
        assert 0 < m < 12 and len(rows) == 12  # kept paths come back too, then the moved ones
        src = out.obs[:, 0, 0].astype(int)  # the source path of each returned one
        kept, moved = src[: 12 - m], src[12 - m :]
        assert sorted(src.tolist()) == list(range(12))
        assert (np.diff(kept) > 0).all() and (np.diff(moved) > 0).all()
        np.testing.assert_array_equal(rows[: 12 - m], ids[kept])
        np.testing.assert_array_equal(out.rewards["dense"][: 12 - m], eps.rewards["dense"][kept])
        want = relabel_episodes(ctx, out, tasks[rows])  # each path's rewards under the task it went to
        np.testing.assert_array_equal(out.rewards["dense"], want.rewards["dense"])


def test_route_counts_exactly_and_the_diagnostics():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ctx, rl = _context(tasks)
    r = RandomRelabeling(RandomRelabelConfig(relabel_prob=0.5), ctx)
    ids = np.arange(4).repeat(3)
    eps = _episodes(np.random.default_rng(10).normal(size=(12, 3, 2)), n_valid=2)
    eps.obs[:, 0, 0] = np.arange(12)
    rl.add(ids, relabel_episodes(ctx, eps, tasks[ids]))
    for it in (3, 3, 4):
        before = r.counts.copy() if r.counts_iteration == it else np.zeros(3)  # counts are per iteration
        rows, out = r.route(ids, eps, iteration=it, phase="posterior")
        assert r.counts_iteration == it and r.counts[0] == before[0] + 12
        m = int(r.counts[1] - before[1])
        assert 0 < m < 12
        src = out.obs[:, 0, 0].astype(int)
        kept, moved = src[: 12 - m], src[12 - m :]
        assert (np.diff(kept) > 0).all() and (np.diff(moved) > 0).all()
        np.testing.assert_array_equal(rows[: 12 - m], ids[kept])
        assert r.counts[2] == before[2] + int((rows[12 - m :] == ids[moved]).sum())
    r.counts[:] = [10, 4, 1]
    batch, info = r.sample(np.array([2, 0, 2]), np.random.default_rng(0), 4)
    assert info == {"relabel/path_fraction": 0.4, "relabel/own_task_share": 0.25}
    np.testing.assert_array_equal(batch.task_ids, [2, 0, 2])
    np.testing.assert_array_equal(batch.tasks, tasks[[2, 0, 2]])
    assert batch.relabeled.dtype == bool and batch.relabeled.tolist() == [False] * 3
    r.counts[:] = 0
    _, info = r.sample(np.array([1]), np.random.default_rng(0), 4)
    assert set(info) == {"relabel/path_fraction", "relabel/own_task_share"}
    assert all(np.isnan(v) for v in info.values())


def test_collection_context_reads_the_sampler_only_when_every_task_has_an_original_path():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, _ = _context(tasks)
    r = RandomRelabeling(RandomRelabelConfig(relabel_prob=0.5), ctx)
    far = _episodes(np.full((2, 2, 2), 5.0), n_valid=1)  # one stored step each, far from every goal
    far = relabel_episodes(ctx, far, tasks[[0, 1]])
    assert (far.rewards["dense"][:, 0] < 0).all() and (far.rewards["sparse"] == 0).all()
    r.route(np.array([0, 1]), far, iteration=0, phase="initial")
    assert r.sampler.sizes.tolist() == [1, 1, 0]
    ctx_tr = r.collection_context(np.array([0, 1]), 4, np.random.default_rng(0), "sparse")
    assert ctx_tr is not None and ctx_tr.reward.shape == (2, 4) and (ctx_tr.reward == 0).all()
    dense = r.collection_context(np.array([1, 0]), 4, np.random.default_rng(0), "dense")
    np.testing.assert_allclose(dense.reward, far.rewards["dense"][[1, 0], :1].repeat(4, 1), rtol=1e-6)
    assert r.collection_context(np.array([0, 2]), 4, np.random.default_rng(0), "sparse") is None


def test_random_relabel_draws_every_task_and_the_sampler_keeps_the_familys_reward_kinds():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ctx, _ = _context(tasks)
    r = RandomRelabeling(RandomRelabelConfig(), ctx)
    ids = np.arange(4).repeat(100)
    eps = _episodes(np.zeros((400, 1, 2)))
    r.counts[2] = 3
    rows, _ = r.assign(ids, eps)
    freq = np.bincount(rows, minlength=4) / 400
    np.testing.assert_allclose(freq, [0.25] * 4, atol=0.09)  # every task, task 0 included
    assert r.counts[2] == 3 + int((rows == ids).sum())
    rows2, _ = r.assign(ids, eps)
    assert r.counts[2] == 3 + int((rows == ids).sum()) + int((rows2 == ids).sum())
    one_kind = PointRobot()
    one_kind.reward_kinds = ("dense",)
    r1 = RandomRelabeling(RandomRelabelConfig(), dataclasses.replace(ctx, family=one_kind))
    assert r1.sampler.reward_kinds == ("dense",)


def test_collection_time_state_round_trip():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, _ = _context(tasks)
    fresh = RandomRelabeling(RandomRelabelConfig(), ctx)
    fresh.load_state_dict(RandomRelabeling(RandomRelabelConfig(), ctx).state_dict())  # a never-used one
    assert fresh.counts_iteration == -1 and fresh.cleared_at.dtype == np.int64
    r = RandomRelabeling(RandomRelabelConfig(relabel_prob=0.5), ctx)
    eps = _episodes(np.random.default_rng(11).normal(size=(4, 3, 2)), n_valid=2)
    r.route(np.array([0, 0, 1, 1]), eps, iteration=0, phase="initial")
    r.route(np.array([1, 1, 1, 1]), eps, iteration=2, phase="posterior")
    state = r.state_dict()
    r.counts[:] = -5
    r.cleared_at[:] = 9
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.cleared_at, [-1, 2, -2])
    assert fresh.counts[0] == 4 and fresh.counts_iteration == 2
    state["counts"][:] = 7
    state["cleared_at"][:] = 7
    assert fresh.counts[0] == 4 and fresh.cleared_at.tolist() == [-1, 2, -2]  # copies
    assert fresh.sampler.sizes.tolist() == [4, 8, 0]
    want = r.sampler.state_dict()
    got = fresh.sampler.state_dict()
    for k in ("obs", "next_obs", "reward/dense"):
        np.testing.assert_array_equal(got[k], want[k])


# --------------------------------------------------------------------------------------------- HFR's networks' inputs


class _NoiseBelief:
    """A posterior whose sample is ``z`` plus standard normal noise drawn from the generator it is sampled with."""

    def __init__(self, z: torch.Tensor) -> None:
        self.z = z

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.z + torch.randn(self.z.shape, generator=generator)


class _NoiseOnline(_Online):
    def current(self) -> _NoiseBelief:
        assert self.z is not None
        return _NoiseBelief(self.z)


class _NoisyPosteriorAgent(FakeAgent):
    """FakeAgent (a = 0) whose posteriors (online and inferred) add noise from the sampling generator."""

    def online_belief(self, n: int) -> _NoiseOnline:
        return _NoiseOnline()

    def infer(self, context) -> _NoiseBelief:
        return _NoiseBelief(context.reward.mean(1, keepdim=True))


def _own_episodes(ctx, starts: np.ndarray, length: int = 1) -> Episodes:
    """One episode per task, task k's starting at ``starts[k]`` and then staying at (k, 1 - k), its own rewards."""
    nxt = np.array([[[float(k), 1.0 - k]] * length for k in range(len(starts))])
    return relabel_episodes(ctx, _episodes(nxt, obs0=starts), ctx.train_tasks[: len(starts)])


def _one_episode_per_task(ctx, rl, starts: np.ndarray, length: int = 1) -> Episodes:
    """:func:`_own_episodes`, stored in ``rl``."""
    eps = _own_episodes(ctx, starts, length)
    rl.add(np.arange(len(starts)), eps)
    return eps


def _seeded_hfr(agent, seed: int, batch: int) -> tuple[HindsightForesightRelabeling, np.ndarray, np.ndarray]:
    """HFR with ``agent`` and a strategy generator seeded ``seed`` over two tasks, each with a one-step own episode
    from its start state; returns ``(strategy, tasks, starts)``."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    ctx = dataclasses.replace(ctx, agent=agent, torch_rng=torch.Generator().manual_seed(seed))
    starts = np.array([[0.5, 0.0], [0.0, 0.2]])
    _one_episode_per_task(ctx, rl, starts)
    return HindsightForesightRelabeling(HFRConfig(utility_batch_size=batch), ctx), tasks, starts


def test_hfr_q_utility_draws_its_actions_from_the_strategys_generator():
    hfr, _, starts = _seeded_hfr(_NoisyAgent(), seed=11, batch=3)
    z = torch.tensor([[[0.5], [-1.0]]])
    torch.manual_seed(123)
    global_state = torch.get_rng_state()
    got = hfr.utility(z, np.array([0, 1])).numpy()
    assert torch.equal(torch.get_rng_state(), global_state)  # the global stream is not drawn from
    # a ~ N(0, 1) from a generator seeded as the strategy's, rows in (path, task, start) order; one start per task
    a0 = torch.randn(6, 2, generator=torch.Generator().manual_seed(11))[:, 0].numpy().reshape(1, 2, 3)
    want = (2 * z.numpy() + starts.sum(-1)[None, :, None] + 3 * a0).mean(-1)  # Q1 = 2 z + sum(s0) + 3 a_0
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_hfr_scores_sample_the_latents_from_the_strategys_generator():
    hfr, tasks, starts = _seeded_hfr(_NoisyPosteriorAgent(), seed=5, batch=2)
    pts = np.array([[[0.3, 0.0], [0.6, 0.0]], [[0.0, 0.1], [0.2, 0.4]]])  # two paths of two steps
    torch.manual_seed(0)
    global_state = torch.get_rng_state()
    cands, u = hfr.scores(_episodes(pts))
    assert torch.equal(torch.get_rng_state(), global_state)
    assert cands.tolist() == [0, 1]
    noise = torch.randn(4, 1, generator=torch.Generator().manual_seed(5)).numpy()[:, 0].reshape(2, 2)  # (p, k)
    for p in range(2):
        for k in range(2):
            zk = -np.linalg.norm(pts[p] - tasks[k], axis=1).sum() + noise[p, k]  # summed dense rewards + noise
            np.testing.assert_allclose(u[p, k], 2 * zk + starts[k].sum(), rtol=1e-5)


def _hfr_with_sampler_paths(
    ctx, rl, starts: np.ndarray, cfg: HFRConfig
) -> tuple[HindsightForesightRelabeling, Episodes]:
    """Each task's own 3-step path in its RL and sampler buffers (dense reward constant per path)."""
    own = _one_episode_per_task(ctx, rl, starts, length=3)
    hfr = HindsightForesightRelabeling(cfg, ctx)
    hfr.route(np.arange(len(starts)), own, iteration=0, phase="initial")
    return hfr, own


def test_log_z_samples_its_latents_from_the_strategys_generator():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    ctx = dataclasses.replace(ctx, agent=_NoisyPosteriorAgent(), torch_rng=torch.Generator().manual_seed(9))
    starts = np.array([[0.1, 0.0], [0.0, 0.3]])
    s = 4
    hfr, own = _hfr_with_sampler_paths(ctx, rl, starts, HFRConfig(utility_batch_size=2, log_z_samples=s))
    c = own.rewards["dense"][:, 0].astype(np.float64)
    torch.manual_seed(1)
    global_state = torch.get_rng_state()
    hfr.update_log_z()
    assert torch.equal(torch.get_rng_state(), global_state)
    # contexts are drawn for tasks [0] * S + [1] * S; sample i of task k: z = c_k + noise[k * S + i]
    noise = torch.randn(2 * s, 1, generator=torch.Generator().manual_seed(9)).numpy()[:, 0].reshape(2, s)
    for k in range(2):
        utilities = 2 * (c[k] + noise[k]) + starts[k].sum()  # Q1 at task k's start state, a = 0
        np.testing.assert_allclose(hfr.log_z[k], np.log(np.mean(np.exp(utilities))), rtol=1e-5)


def test_log_z_reads_the_configured_context_reward_kind():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    ctx = dataclasses.replace(ctx, context_reward="sparse")
    starts = np.array([[0.1, 0.0], [0.0, 0.3]])
    own = _own_episodes(ctx, starts, length=3)
    own.rewards["sparse"][:] = np.array([[0.25], [-0.75]])  # stored sparse rewards unlike the dense ones (< -0.5)
    assert (own.rewards["dense"] < -0.5).all()
    rl.add(np.arange(2), own)
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=2, log_z_samples=3), ctx)
    hfr.route(np.arange(2), own, iteration=0, phase="initial")
    hfr.update_log_z()
    # z = mean sparse context reward d_k; every sample: Q1 = 2 d_k + sum(s0_k)
    np.testing.assert_allclose(hfr.log_z, 2 * np.array([0.25, -0.75]) + starts.sum(-1), rtol=1e-5)


def test_hfr_bellman_utility_reads_the_configured_rl_reward_kind():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    ctx = dataclasses.replace(ctx, rl_reward="sparse")
    starts = np.array([[0.1, 0.0], [0.0, 0.3]])
    own = _own_episodes(ctx, starts, length=1)  # one transition per task: s0 -> (k, 1 - k)
    own.rewards["sparse"][:] = np.array([[0.25], [-0.75]])
    rl.add(np.arange(2), own)
    hfr = HindsightForesightRelabeling(HFRConfig(utility="hfr-bellman", utility_batch_size=4), ctx)
    z = torch.tensor([[[0.5], [-1.0]]])
    got = hfr.utility(z, np.arange(2)).numpy()
    for k, d in enumerate((0.25, -0.75)):
        q1 = 2 * z[0, k, 0].item() + starts[k].sum()  # a = 0
        y = d + 0.9 * float(k)  # V_target(s') = s'_x = k, not terminal
        np.testing.assert_allclose(got[0, k], -((q1 - y) ** 2 + (q1 + 1 - y) ** 2), rtol=1e-5)


def test_log_z_covers_exactly_the_tasks_with_an_episode_and_a_sampler_transition():
    """Task 0: one stored episode of a single step (in both buffers) and the only task scored; task 1: an RL episode
    but nothing in the sampler buffer; task 2: nothing. Only task 0's estimate changes; with no task in the sampler
    buffer nothing does."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, rl = _context(tasks)
    starts = np.array([[0.1, 0.0], [0.0, 0.3]])
    own = _one_episode_per_task(ctx, rl, starts, length=1)
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=2, log_z_samples=3), ctx)
    hfr.log_z[:] = [3.0, 4.0, 5.0]
    hfr.update_log_z()  # the sampler buffer is empty: nothing to estimate
    assert hfr.log_z.tolist() == [3.0, 4.0, 5.0]
    hfr.route(np.array([0]), take_episodes(own, np.array([0])), iteration=0, phase="initial")
    assert hfr.sampler.sizes.tolist() == [1, 0, 0] and rl.episode_counts.tolist() == [1, 1, 0]
    hfr.update_log_z()
    c0 = float(own.rewards["dense"][0, 0])  # z = the single context reward; Q1 = 2 z + sum(s0)
    np.testing.assert_allclose(hfr.log_z, [2 * c0 + starts[0].sum(), 4.0, 5.0], rtol=1e-5)


class _RecordingQ(torch.nn.Module):
    def __init__(self, inner: torch.nn.Module, log: list, name: str) -> None:
        super().__init__()
        self.inner, self.log, self.name = inner, log, name

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.log.append((self.name, x.device.type, x.dtype))
        return self.inner(x)


class _RecordingAgent(FakeAgent):
    """FakeAgent on ``device`` that records the device and dtype of every tensor it is given."""

    def __init__(self, device: str = "cpu") -> None:
        super().__init__()
        self.device = torch.device(device)
        self.log: list = []
        self.qf = _RecordingQ(self.qf, self.log, "qf")
        self.target_vf = _RecordingQ(self.target_vf, self.log, "target_vf")

    def act(self, obs, z, deterministic=False, generator=None):
        self.log += [("act obs", obs.device.type, obs.dtype), ("act z", z.device.type, z.dtype)]
        return SimpleNamespace(action=torch.zeros(obs.shape[0], 2, device=obs.device))

    def online_belief(self, n: int):
        log = self.log

        class Belief:
            def observe(self, context, valid) -> None:
                log.append(("observe valid", valid.device.type, valid.dtype))
                for k in ("obs", "reward", "next_obs"):
                    log.append((f"observe {k}", getattr(context, k).device.type, None))

            def current(self):
                return _Belief(torch.zeros(n, 1))

        return Belief()

    def infer(self, context) -> _Belief:
        self.log += [(f"infer {k}", getattr(context, k).device.type, None) for k in ("obs", "reward", "next_obs")]
        return _Belief(torch.zeros(context.reward.shape[0], 1))


def _devices(log: list) -> set[str]:
    return {d for _, d, _ in log}


def test_utilities_run_on_the_agents_device():
    """On torch's data-less meta device (a stand-in for an accelerator): start states, transitions and latents all
    reach the networks there, and the utility stays there."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    agent = _RecordingAgent("meta")
    ctx = dataclasses.replace(ctx, agent=agent, device=torch.device("meta"))
    _one_episode_per_task(ctx, rl, np.array([[0.1, 0.0], [0.0, 0.3]]))
    z = torch.zeros(1, 2, 1, device="meta")
    for utility in ("hfr-q", "hfr-bellman"):
        agent.log.clear()
        hfr = HindsightForesightRelabeling(HFRConfig(utility=utility, utility_batch_size=2), ctx)
        u = hfr.utility(z, np.arange(2))
        assert u.device.type == "meta" and tuple(u.shape) == (1, 2), utility
        names = {name for name, _, _ in agent.log}
        assert names == ({"act obs", "act z", "qf"} if utility == "hfr-q" else {"qf", "target_vf"}), utility
        assert _devices(agent.log) == {"meta"}, (utility, agent.log)


def test_scores_and_log_z_hand_the_context_over_on_the_agents_device():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    agent = _RecordingAgent("meta")
    ctx = dataclasses.replace(ctx, agent=agent, device=torch.device("meta"))
    hfr, _ = _hfr_with_sampler_paths(ctx, rl, np.array([[0.1, 0.0], [0.0, 0.3]]), HFRConfig(log_z_samples=2))
    seen = []

    def utility(z, cands):  # the utilities themselves are checked on the meta device above
        seen.append((tuple(z.shape), cands.tolist()))
        return torch.zeros(z.shape[0], len(cands))

    hfr.utility = utility
    cands, u = hfr.scores(_episodes(np.zeros((3, 2, 2))))
    assert cands.tolist() == [0, 1] and u.shape == (3, 2) and seen == [((3, 2, 1), [0, 1])]
    assert {name for name, _, _ in agent.log} == {"observe valid", "observe obs", "observe reward", "observe next_obs"}
    assert _devices(agent.log) == {"meta"} and agent.log[0][2] == torch.bool, agent.log
    agent.log.clear()
    hfr.update_log_z()
    assert seen[1] == ((2, 2, 1), [0, 1])  # [S, N, latent]
    assert {name for name, _, _ in agent.log} == {"infer obs", "infer reward", "infer next_obs"}
    assert _devices(agent.log) == {"meta"}, agent.log


def test_start_states_reach_the_networks_as_float32_from_a_float64_buffer():
    """The replay stores float32; a buffer handing back float64 observations still gives the networks float32."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, rl = _context(tasks)
    agent = _RecordingAgent()
    starts = np.array([[0.1, 0.0], [0.0, 0.3]])
    _one_episode_per_task(ctx, rl, starts)
    plain = rl.gather_field
    rl.gather_field = lambda *a: plain(*a).astype(np.float64)
    assert rl.gather_field("obs", np.array([0]), np.array([[0]])).dtype == np.float64
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=2), dataclasses.replace(ctx, agent=agent))
    z = torch.tensor([[[0.5], [-1.0]]])
    u = hfr.utility(z, np.arange(2))
    assert u.dtype == torch.float32
    assert {dt for _, _, dt in agent.log} == {torch.float32}, agent.log
    np.testing.assert_allclose(u.numpy(), 2 * z.numpy()[..., 0] + starts.sum(-1), rtol=1e-6)


# ------------------------------------------------------------------------------------ HIPI's scores, its edges


def _hipi_with_sampler(ctx, paths: dict[int, np.ndarray]) -> HIPIRelabeling:
    """HIPI whose sampler holds, for each task k of ``paths``, one own path through ``paths[k]`` ``[L_k, 2]``
    (next states; a start at the origin), rewards recomputed under task k."""
    hipi = HIPIRelabeling(HIPIConfig(), ctx)
    for k, nxt in paths.items():
        own = relabel_episodes(ctx, _episodes(np.asarray(nxt, float)[None]), ctx.train_tasks[[k]])
        hipi.route(np.array([k]), own, iteration=0, phase="initial")
    return hipi


def test_hipi_scores_cover_exactly_the_tasks_with_a_sampler_transition():
    """Task 0: a single stored transition (dense reward -0.5); task 1: three (-0.8 each); task 2: none. The
    candidates are tasks 0 and 1; z_k = the mean context reward, Q1 = 2 z + sum(obs) + 3 a_0."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, _ = _context(tasks)
    hipi = _hipi_with_sampler(ctx, {0: [[0.5, 0.0]], 1: [[0.0, 0.2]] * 3})
    assert hipi.sampler.sizes.tolist() == [1, 3, 0]
    path = _episodes(np.array([[[0.1, 0.2], [0.3, 0.0]]]))  # obs: (0, 0), (0.1, 0.2)
    cands, q = hipi.scores(path)
    assert cands.tolist() == [0, 1] and q.shape == (1, 2, 2) and q.dtype == np.float64
    sum_obs = np.array([0.0, 0.3])
    np.testing.assert_allclose(q[0], 2 * np.array([-0.5, -0.8])[None, :] + sum_obs[:, None], rtol=1e-6)


def test_hipi_scores_read_the_configured_context_reward_kind():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, _ = _context(tasks)
    ctx = dataclasses.replace(ctx, context_reward="sparse")
    hipi = HIPIRelabeling(HIPIConfig(), ctx)
    own = _own_episodes(ctx, np.array([[0.1, 0.0], [0.0, 0.3]]), length=3)
    own.rewards["sparse"][:] = np.array([[0.25], [-0.75]])  # stored sparse rewards unlike the dense ones (< -0.5)
    assert (own.rewards["dense"] < -0.5).all()
    hipi.route(np.arange(2), own, iteration=0, phase="initial")
    path = _episodes(np.array([[[0.2, 0.0]]]), obs0=np.array([[0.4, 0.5]]))
    cands, q = hipi.scores(path)
    assert cands.tolist() == [0, 1]
    np.testing.assert_allclose(q[0, 0], 2 * np.array([0.25, -0.75]) + 0.9, rtol=1e-6)  # Q1 = 2 d_k + sum(obs)


def test_hipi_scores_sample_the_latents_from_the_strategys_generator():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, _ = _context(tasks)
    ctx = dataclasses.replace(ctx, agent=_NoisyPosteriorAgent(), torch_rng=torch.Generator().manual_seed(5))
    hipi = _hipi_with_sampler(ctx, {0: [[0.5, 0.0]] * 2, 1: [[0.0, 0.2]] * 2})  # dense rewards -0.5, -0.8
    path = _episodes(np.array([[[0.3, 0.0], [0.6, 0.1]], [[0.0, 0.1], [0.2, 0.4]]]))
    torch.manual_seed(0)
    global_state = torch.get_rng_state()
    cands, q = hipi.scores(path)
    assert torch.equal(torch.get_rng_state(), global_state)  # the global stream is not drawn from
    assert cands.tolist() == [0, 1]
    noise = torch.randn(2, 1, generator=torch.Generator().manual_seed(5)).numpy()[:, 0]  # one sample per task
    z = np.array([-0.5, -0.8]) + noise
    sum_obs = np.array([[0.0, 0.3], [0.0, 0.1]])  # obs: the origin, then the first next state
    np.testing.assert_allclose(q, 2 * z[None, None, :] + sum_obs[:, :, None], rtol=1e-5, atol=1e-6)


class _HostQ(torch.nn.Module):
    """Twin Q of zeros on the CPU whatever its input's device (a data-less meta input has nothing to compute on)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(2, x.shape[0], 1)


class _DeviceAgent(_RecordingAgent):
    """:class:`_RecordingAgent` whose posterior sample lives on its context's device and whose Q is :class:`_HostQ`."""

    def __init__(self, device: str) -> None:
        super().__init__(device)
        self.qf = _RecordingQ(_HostQ(), self.log, "qf")

    def infer(self, context) -> _Belief:
        super().infer(context)
        return _Belief(torch.zeros(context.reward.shape[0], 1, device=context.reward.device))


def test_hipi_scores_run_on_the_agents_device():
    """On the meta device: the context reaches the encoder there and the transitions and latents reach Q there."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, _ = _context(tasks)
    agent = _DeviceAgent("meta")
    ctx = dataclasses.replace(ctx, agent=agent, device=torch.device("meta"))
    hipi = _hipi_with_sampler(ctx, {0: [[0.5, 0.0]], 1: [[0.0, 0.2]]})
    cands, q = hipi.scores(_episodes(np.zeros((3, 2, 2))))
    assert cands.tolist() == [0, 1] and q.shape == (3, 2, 2)
    assert [name for name, _, _ in agent.log] == ["infer obs", "infer reward", "infer next_obs", "qf"]
    assert _devices(agent.log) == {"meta"} and agent.log[-1][2] == torch.float32, agent.log


def test_hipi_scores_hand_float32_transitions_to_q_from_float64_episodes():
    tasks = np.array([[1.0, 0.0], [0.0, 1.0]])
    ctx, _ = _context(tasks)
    agent = _RecordingAgent()
    ctx = dataclasses.replace(ctx, agent=agent)
    hipi = _hipi_with_sampler(ctx, {0: [[0.5, 0.0]], 1: [[0.0, 0.2]]})
    path = _episodes(np.array([[[0.3, 0.0], [0.6, 0.1]]]))  # obs: (0, 0), (0.3, 0)
    action = np.array([[[0.5, 0.0], [-0.25, 1.0]]])
    path = dataclasses.replace(path, obs=path.obs.astype(np.float64), action=action)
    assert path.obs.dtype == path.action.dtype == np.float64
    _, q = hipi.scores(path)
    assert {dt for name, _, dt in agent.log if name == "qf"} == {torch.float32}, agent.log
    want = np.array([0.0, 0.3]) + 3 * action[0, :, 0]  # the recording agent's posterior gives z = 0 for each task
    np.testing.assert_allclose(q[0], np.stack([want, want], -1), rtol=1e-6)


def test_random_relabel_relabels_every_path_by_default_and_hfr_and_hipi_half():
    """HFR's code: its ``random`` branch relabels every collected path; hfr-q, hfr-bellman and hipi flip a 0.5 coin
    (``collect_data_new``). The preset and the config class agree, and a default random-relabel moves every path
    of a round (0.5 stays available as ``relabel.relabel_prob=0.5``)."""
    assert RandomRelabelConfig().relabel_prob == 1.0
    assert make_config("point-robot", algo="random-relabel").relabel.relabel_prob == 1.0
    for algo in ("hfr", "hipi"):
        assert make_config("point-robot", algo=algo).relabel.relabel_prob == 0.5
    half = apply_overrides(make_config("point-robot", algo="random-relabel"), {"relabel.relabel_prob": "0.5"})
    assert half.relabel.relabel_prob == 0.5
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    ctx, _ = _context(tasks)
    r = RandomRelabeling(RandomRelabelConfig(), ctx)
    ids = np.arange(4).repeat(5)
    eps = _episodes(np.random.default_rng(1).normal(size=(20, 3, 2)))
    for it in range(1, 4):
        rows, _ = r.route(ids, eps, iteration=it, phase="posterior")
        assert len(rows) == 20 and r.counts[0] == r.counts[1] == 20  # routed == relabelled


def test_hfr_q_start_states_are_first_observations_of_the_rl_buffers_episodes():
    """HFR draws start states from task k's RL buffer (``sample_start_obs``). Here the RL, encoder and sampler
    buffers hold different 3-step episodes, and only the RL episodes' first observations give the utility
    ``U_k = 2 z_k + mean sum(s0)`` (FakeAgent, a = 0); a task with an episode in the encoder buffer only is not a
    candidate."""
    tasks = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    ctx, rl = _context(tasks)
    enc = TaskReplay(len(tasks), 100, 2, 2, ctx.family.reward_kinds)
    ctx = dataclasses.replace(ctx, encoder=enc)

    def eps(starts: np.ndarray, later: float) -> Episodes:  # 3 steps from each start, then at (later, later)
        nxt = np.full((len(starts), 3, 2), later)
        return _episodes(nxt + np.arange(3)[None, :, None], obs0=starts)

    rl_starts = np.array([[0.5, 0.0], [0.0, 0.2]])
    rl.add(np.array([0, 1]), relabel_episodes(ctx, eps(rl_starts, 2.0), tasks[[0, 1]]))
    # the encoder's episodes start elsewhere too: a one-step episode first, so its second starts at step 1
    enc.add(np.array([0, 1, 2]), relabel_episodes(ctx, _episodes(np.full((3, 1, 2), -5.0)), tasks))
    enc.add(np.array([0, 1, 2]), relabel_episodes(ctx, eps(np.full((3, 2), -1.0), -3.0), tasks))
    hfr = HindsightForesightRelabeling(HFRConfig(utility_batch_size=8), ctx)
    sampler_eps = eps(np.full((2, 2), 7.0), 8.0)
    hfr.route(np.array([0, 1]), relabel_episodes(ctx, _episodes(np.full((2, 1, 2), 6.0)), tasks[[0, 1]]), 0, "initial")
    hfr.route(np.array([0, 1]), relabel_episodes(ctx, sampler_eps, tasks[[0, 1]]), iteration=0, phase="initial")
    assert rl.episode_counts.tolist() == [1, 1, 0] and enc.episode_counts.tolist() == [2, 2, 2]
    assert hfr.candidates().tolist() == [0, 1] and hfr.sampler.episode_counts.tolist() == [2, 2, 0]
    z = torch.tensor([[[0.5], [-1.0]]])
    got = hfr.utility(z, np.array([0, 1])).numpy()
    np.testing.assert_allclose(got, 2 * z.numpy()[..., 0] + rl_starts.sum(-1)[None], rtol=1e-6)
