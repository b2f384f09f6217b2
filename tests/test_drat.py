"""DRaT, IST and AIR (relabel/drat.py) and the dynamics model (models/dynamics.py): oracle tests against values
computed independently (closed form, exact dynamic programming in NumPy, hand tables), Monte-Carlo checks of
unbiasedness, and pipeline properties (own-task rows keep PEARL's target, nothing transferred = PEARL)."""

from __future__ import annotations

import copy
import csv
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from metarelabel import apply_overrides, make_config, train
from metarelabel.collect import rollout
from metarelabel.config import ConfigError
from metarelabel.config.validate import validate
from metarelabel.data.types import Episodes
from metarelabel.models.dynamics import TaskDynamicsModel
from metarelabel.relabel import drat as drat_mod
from metarelabel.relabel.base import standard_batches
from metarelabel.relabel.drat import (
    air_assign,
    backward_targets,
    discounted_returns,
    dynamics_log_ratio,
    floor_statistics,
    policy_log_ratio,
    rho_var,
    top_return_assign,
)
from metarelabel.train import Trainer
from tests.test_config_cli import TINY


@pytest.fixture(autouse=True)
def _one_thread():
    """Small tensors: one intra-op thread is several times faster than two on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ----------------------------------------------------------------------------------------- a tabular MDP

GAMMA, H = 0.9, 3
R = np.array([[1.0, 0.0], [0.0, 2.0]])  # r(s, a)
PI = np.array([[0.8, 0.2], [0.3, 0.7]])  # target policy pi_j(a | s)
MU = np.array([[0.4, 0.6], [0.5, 0.5]])  # behaviour policy mu(a | s) of the source task
P_J = np.array([[[0.9, 0.1], [0.2, 0.8]], [[0.5, 0.5], [0.1, 0.9]]])  # p_j(s' | s, a)
P_I = np.array([[[0.6, 0.4], [0.5, 0.5]], [[0.3, 0.7], [0.4, 0.6]]])  # p_i(s' | s, a): the source dynamics


def exact_values() -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon V_t(s), Q_t(s, a) of pi under p_j, t = 0..H (V_H = 0), by backward induction."""
    v = np.zeros((H + 1, 2))
    q = np.zeros((H, 2, 2))
    for t in range(H - 1, -1, -1):
        q[t] = R + GAMMA * P_J @ v[t + 1]
        v[t] = (PI * q[t]).sum(1)
    return v, q


def sample_source(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` trajectories of length H from s_0 = 0 under (mu, p_i): states [n, H + 1], actions [n, H]."""
    s = np.zeros((n, H + 1), np.int64)
    a = np.zeros((n, H), np.int64)
    for t in range(H):
        a[:, t] = (rng.random(n) < MU[s[:, t], 1]).astype(np.int64)
        s[:, t + 1] = (rng.random(n) < P_I[s[:, t], a[:, t], 1]).astype(np.int64)
    return s, a, np.zeros(n)


def _dr_inputs(s, a, q_offset=0.0):
    v, q = exact_values()
    n = s.shape[0]
    t = np.arange(H)[None, :]
    v_s = v[t, s[:, :H]]
    q_sa = q[t, s[:, :H], a] + q_offset
    r = R[s[:, :H], a]
    rho_pi = PI[s[:, :H], a] / MU[s[:, :H], a]
    rho_d = P_J[s[:, :H], a, s[:, 1:]] / P_I[s[:, :H], a, s[:, 1:]]
    as_t = {
        k: torch.as_tensor(x, dtype=torch.float64) for k, x in dict(v=v_s, q=q_sa, r=r, rp=rho_pi, rd=rho_d).items()
    }
    zeros = torch.zeros(n, H, dtype=torch.float64)
    valid = torch.ones(n, H, dtype=torch.bool)
    return v, as_t, zeros, valid


@pytest.mark.parametrize("q_offset", [0.0, 0.7])
def test_dr_target_is_unbiased_with_true_ratios(q_offset):
    """With the true policy and dynamics ratios the DR estimate of V_j(s_0) is unbiased, with the exact Q and
    (doubly robust) with a wrong one; Monte-Carlo over 200k source trajectories, within 4 standard errors."""
    s, a, _ = sample_source(200_000, np.random.default_rng(0))
    v, x, zeros, valid = _dr_inputs(s, a, q_offset)
    v_s = x["v"] + q_offset  # V = E_pi[Q]: the offset moves both (a consistent, wrong model)
    tail = torch.zeros(s.shape[0], dtype=torch.float64)  # V_H = 0: the horizon ends the task
    out = backward_targets("dr", v_s, x["q"], tail, x["r"], x["rp"], x["rd"], zeros, valid, GAMMA)
    est = out[:, 0].numpy()
    se = est.std() / math.sqrt(est.size)
    assert abs(est.mean() - v[0, 0]) < 4 * se, (est.mean(), v[0, 0], se)
    # and the naive estimate that ignores the dynamics ratio is biased here (the test can fail)
    naive = backward_targets("dr", v_s, x["q"], tail, x["r"], x["rp"], torch.ones_like(x["rd"]), zeros, valid, GAMMA)
    if q_offset:
        assert abs(naive[:, 0].numpy().mean() - v[0, 0]) > 10 * se


def test_is_target_is_unbiased_on_a_bandit():
    """One-step episodes ending in a terminal: the IS target rho_pi * r is unbiased for E_pi[r]."""
    rng = np.random.default_rng(1)
    mu, pi, r = np.array([0.5, 0.3, 0.2]), np.array([0.1, 0.2, 0.7]), np.array([1.0, -2.0, 3.0])
    n = 200_000
    a = rng.choice(3, size=n, p=mu)
    lr, lo, hi = policy_log_ratio(torch.as_tensor(np.log(pi[a])), torch.as_tensor(np.log(mu[a])), -20.0, 20.0)
    assert not lo.any() and not hi.any()
    one = torch.ones(n, 1, dtype=torch.float64)
    est = backward_targets(
        "is",
        one * 0,
        one * 0,
        one[:, 0] * 0,
        torch.as_tensor(r[a])[:, None],
        lr.exp()[:, None],
        one,
        one,
        one.bool(),
        0.9,
    )[:, 0].numpy()
    assert abs(est.mean() - (pi * r).sum()) < 4 * est.std() / math.sqrt(n)
    assert abs(r[a].mean() - (pi * r).sum()) > 0.5  # unweighted rewards would be far off


def test_dr_reduces_to_the_td_target_when_the_ratios_are_one():
    """rho_pi = rho_d = 1 and a Bellman-consistent Q (Q = r + gamma V(s')): every bootstrap is V(s'), PEARL's TD
    target; and a one-step cut trajectory bootstraps from V(s_1) whatever Q is."""
    g = torch.Generator().manual_seed(0)
    p, length = 5, 4
    v_all = torch.randn(p, length + 1, generator=g, dtype=torch.float64)
    r = torch.randn(p, length, generator=g, dtype=torch.float64)
    q = r + 0.95 * v_all[:, 1:]
    one, zero = torch.ones(p, length, dtype=torch.float64), torch.zeros(p, length, dtype=torch.float64)
    valid = torch.ones(p, length, dtype=torch.bool)
    out = backward_targets("dr", v_all[:, :-1], q, v_all[:, -1], r, one, one, zero, valid, 0.95)
    torch.testing.assert_close(out, v_all)
    q_any = torch.randn(p, 1, generator=g, dtype=torch.float64)
    out1 = backward_targets(
        "dr", v_all[:, :1], q_any, v_all[:, 1], r[:, :1], one[:, :1], one[:, :1], zero[:, :1], valid[:, :1], 0.95
    )
    torch.testing.assert_close(out1[:, 1], v_all[:, 1])


def test_backward_targets_by_hand_terminal_cut_and_padding():
    """Hand-computed: a 2-step trajectory cut by the time limit (tail V(s_2) = 10), and a 1-step trajectory that
    ends in a true terminal (padded to 2 steps): after the terminal nothing is bootstrapped."""
    gamma = 0.5
    v = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    q = torch.tensor([[1.5, 2.5], [4.0, 0.0]])
    r = torch.tensor([[1.0, 1.0], [2.0, 0.0]])
    rp = torch.tensor([[0.5, 2.0], [0.25, 1.0]])
    rd = torch.tensor([[0.8, 0.6], [0.9, 1.0]])
    done = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    valid = torch.tensor([[True, True], [True, False]])
    tail = torch.tensor([10.0, 7.0])
    out = backward_targets("dr", v, q, tail, r, rp, rd, done, valid, gamma)
    v1 = 2.0 + 2.0 * (1.0 + 0.5 * 0.6 * 10.0 - 2.5)  # 5.0
    v0 = 1.0 + 0.5 * (1.0 + 0.5 * 0.8 * v1 - 1.5)  # 1.75
    w0 = 3.0 + 0.25 * (2.0 + 0.0 - 4.0)  # 2.5: the terminal stops the bootstrap
    torch.testing.assert_close(out, torch.tensor([[v0, v1, 10.0], [w0, 7.0, 7.0]]))
    out_is = backward_targets("is", v, q, tail, r, rp, rd, done, valid, gamma)
    i1 = 2.0 * (1.0 + 0.5 * 0.6 * 10.0)
    torch.testing.assert_close(out_is[:, :2], torch.tensor([[0.5 * (1.0 + 0.5 * 0.8 * i1), i1], [0.25 * 2.0, 7.0]]))


def test_rho_var_and_discounted_returns_by_hand():
    # Eq. 10: (rho_pi gamma V(s') - V(s)) / (gamma rho_pi V~(s'))
    got = rho_var(torch.tensor(0.5), torch.tensor(1.0), torch.tensor(4.0), torch.tensor(2.0), 0.9)
    assert float(got) == pytest.approx((0.5 * 0.9 * 4.0 - 1.0) / (0.9 * 0.5 * 2.0))
    rew = np.array([[1.0, 2.0, 4.0]])
    assert discounted_returns(rew, np.array([[True, True, False]]), 0.5)[0] == pytest.approx(1.0 + 1.0)


# ----------------------------------------------------------------------------------------- weights


def test_stored_action_has_log_ratio_zero_under_its_own_behaviour_distribution():
    """Episodes collected by PEARL's policy: the stored log-probability and pre-tanh action give log rho_pi = 0
    under the latent they were collected with (saturated actions included), and not under another latent."""
    cfg = apply_overrides(make_config("point-robot-far", algo="drat"), {**TINY, "device": "cpu"})
    tr = Trainer.create(cfg)
    with torch.no_grad():  # a policy wide enough to saturate some actions
        tr.agent.policy.log_std_head.bias.fill_(1.5)
    z = torch.randn(3, tr.agent.latent_dim, generator=torch.Generator().manual_seed(0))
    eps = rollout(tr.envs.get(3), tr.agent, tr.split.train[:3], z, tr.family.horizon, tr.act_rng)
    assert (np.abs(eps.action) == 1.0).any(), "the premise: some actions are saturated in float32"
    obs, pre = torch.from_numpy(eps.obs), torch.from_numpy(eps.pre_tanh)
    zz = z[:, None, :].expand(3, tr.family.horizon, -1)
    with torch.no_grad():
        lr, lo, hi = policy_log_ratio(tr.agent.log_prob(obs, zz, pre), torch.from_numpy(eps.log_prob), -20.0, 2.3)
        other = tr.agent.log_prob(obs, zz + 3.0, pre) - torch.from_numpy(eps.log_prob)
    torch.testing.assert_close(lr, torch.zeros_like(lr), atol=1e-4, rtol=0)
    assert not lo.any() and not hi.any()
    assert other.abs().max() > 1e-3


def test_policy_log_ratio_clamps_and_reports():
    lr, lo, hi = policy_log_ratio(torch.tensor([0.0, -50.0, 5.0]), torch.tensor([0.0, 0.0, 0.0]), -20.0, math.log(10))
    torch.testing.assert_close(lr, torch.tensor([0.0, -20.0, math.log(10)]))
    assert lo.tolist() == [False, True, False] and hi.tolist() == [False, False, True]


def test_dynamics_log_ratio_closed_form():
    """log N(s'; mu, sd) - log N(s'; s', sigma) per the paper's Alg. 1, line 10 (NumPy closed form)."""
    mu, sd, s1 = np.array([0.1, -0.2, 0.4]), np.array([0.5, 0.2, 1.0]), np.array([0.3, 0.1, 0.0])
    logn = (-0.5 * ((s1 - mu) / sd) ** 2 - np.log(sd) - 0.5 * np.log(2 * np.pi)).sum()
    log_p = torch.tensor(logn)
    log_std = torch.as_tensor(np.log(sd))
    s1_t = torch.as_tensor(s1)
    model_sigma = float(dynamics_log_ratio(log_p, log_std, s1_t, None, per_dim=False))
    assert model_sigma == pytest.approx(-0.5 * (((s1 - mu) / sd) ** 2).sum())
    fixed = float(dynamics_log_ratio(log_p, log_std, s1_t, 0.3, per_dim=False))
    assert fixed == pytest.approx(logn + 3 * (np.log(0.3) + 0.5 * np.log(2 * np.pi)))
    assert float(dynamics_log_ratio(log_p, log_std, s1_t, 0.3, per_dim=True)) == pytest.approx(fixed / 3)
    # the heads ratio: the source head's density replaces N(s'; s', sigma), whatever sigma says
    mu_i, sd_i = np.array([0.2, 0.0, -0.1]), np.array([0.4, 0.3, 0.8])
    logn_i = (-0.5 * ((s1 - mu_i) / sd_i) ** 2 - np.log(sd_i) - 0.5 * np.log(2 * np.pi)).sum()
    for sigma in (None, 0.3):
        heads = float(dynamics_log_ratio(log_p, log_std, s1_t, sigma, per_dim=False, log_p_source=torch.tensor(logn_i)))
        assert heads == pytest.approx(logn - logn_i)
    per_dim = dynamics_log_ratio(log_p, log_std, s1_t, None, per_dim=True, log_p_source=torch.tensor(logn_i))
    assert float(per_dim) == pytest.approx((logn - logn_i) / 3)


# ----------------------------------------------------------------------------------------- selection


def test_air_assignment_matches_a_hand_table():
    """3 candidates (collected in tasks 0, 1, 2) x 3 tasks, plus 2 cached return vectors.

    Reference set = the 3 candidates + the cache; percentile = share of the 5 reference returns strictly below:

    ==========  =======  =======  =======  ==========================================================
    candidate   task 0   task 1   task 2   assigned
    ==========  =======  =======  =======  ==========================================================
    0 (own 0)   4/5      3/5      1/5      task 1 (highest percentile among the other tasks)
    1 (own 1)   3/5      4/5      3/5      task 2 (tie 3/5 with task 0; return 7 > 1)
    2 (own 2)   0/5      0/5      4/5      task 0 or 1 (tie in percentile and return: uniform)
    ==========  =======  =======  =======  ==========================================================
    """
    cand = np.array([[9.0, 0.5, 4.0], [1.0, 9.0, 7.0], [0.0, 0.0, 9.0]])
    cache = np.array([[0.2, 0.4, 1.0], [0.5, 0.3, 6.0]])
    source = np.array([0, 1, 2])
    reference = np.concatenate([cand, cache])
    pct_table = np.array([[4, 3, 1], [3, 4, 3], [0, 0, 4]]) / 5
    seen = set()
    for seed in range(20):
        tgt, pct = air_assign(cand, source, reference, np.random.default_rng(seed))
        np.testing.assert_allclose(pct, pct_table)
        assert tgt[:2].tolist() == [1, 2]
        seen.add(int(tgt[2]))
    assert seen == {0, 1}


def test_top_return_assignment_by_hand():
    """Every target gets the k best trajectories of the other tasks: returns 3, 7, 5 in tasks 0, 1, 2."""
    cand, tgt = top_return_assign(np.array([3.0, 7.0, 5.0]), np.array([0, 1, 2]), 3, 1)
    assert sorted(zip(tgt.tolist(), cand.tolist(), strict=True)) == [(0, 1), (1, 2), (2, 1)]
    cand, tgt = top_return_assign(np.array([3.0, 7.0, 5.0]), np.array([0, 1, 2]), 3, 2)
    assert sorted(zip(tgt.tolist(), cand.tolist(), strict=True)) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]


def test_top_return_ties_go_to_the_earlier_candidate():
    """Equal returns rank by candidate index (sparse tasks give many ties): with returns 1, 0, 1, 0, ... the best
    four are candidates 0, 2, 4, 6, so task 1 gets 0, 2, 4 and task 0 (its own 0 dropped) 2, 4, 6."""
    returns = np.array([1.0, 0.0] * 30)
    cand, tgt = top_return_assign(returns, np.arange(60), 60, 3)
    got = {int(t): sorted(cand[tgt == t].tolist()) for t in (0, 1, 2, 59)}
    assert got == {0: [2, 4, 6], 1: [0, 2, 4], 2: [0, 4, 6], 59: [0, 2, 4]}


def test_clamp_masks_and_floor_statistics_exclude_their_bounds():
    """A log-ratio exactly at a bound is not clamped (neither mask), and a |V~(s')| exactly at eps is left out of the
    floor statistics (Eq. 10 divides by it)."""
    lr, lo, hi = policy_log_ratio(torch.tensor([-1.0, 3.0, -4.0]), torch.tensor([1.0, 1.0, 1.0]), -2.0, 2.0)
    assert lr.tolist() == [-2.0, 2.0, -2.0] and lo.tolist() == [False, False, True] and hi.tolist() == [False] * 3
    rv = torch.tensor([0.5, 0.7, 2.0, -1.0])
    vt = torch.tensor([1e-6, 1.0, 1.0, -1.0])
    total, count = floor_statistics(rv, vt, torch.ones(4, dtype=torch.bool), torch.zeros(4))
    assert count == 3 and total == pytest.approx(0.7 + 1.0 + 0.0)


# ----------------------------------------------------------------------------------------- the model


def test_dynamics_model_learns_each_tasks_own_dynamics():
    """Three linear-Gaussian tasks s' = s + A_i a + 0.15 eps: the per-task heads reach the true NLL on held-out
    data, each head is worse on another task's data, and a state_dict round trip keeps the densities."""
    g = torch.Generator().manual_seed(0)
    n_tasks, b, d = 3, 128, 2
    gain, noise = torch.tensor([1.5, -3.0, 6.0]), 0.15  # state changes of scale ~4: the normaliser matters

    def batch():
        s = torch.randn(n_tasks, b, d, generator=g)
        act = torch.rand(n_tasks, b, 1, generator=g) * 2 - 1
        return s, act, s + gain[:, None, None] * act + noise * torch.randn(n_tasks, b, d, generator=g)

    m = TaskDynamicsModel(n_tasks, d, 1, (32,), 1e-2, torch.device("cpu"), g)
    ids = torch.arange(n_tasks)
    for _ in range(300):
        m.train_step(ids, *batch())
    s, act, s1 = batch()
    true_nll = d * (0.5 + math.log(noise) + 0.5 * math.log(2 * math.pi))  # E[-log N(x; mu, noise^2)] per dim
    nll = m.per_task_nll(ids, s, act, s1, torch.ones(n_tasks, b))
    assert (nll - true_nll).abs().max() < 0.25, (nll, true_nll)
    swapped = m.per_task_nll(ids.roll(1), s, act, s1, torch.ones(n_tasks, b))
    assert (swapped > nll + 5).all()
    fresh = TaskDynamicsModel(n_tasks, d, 1, (32,), 1e-2, torch.device("cpu"), torch.Generator().manual_seed(9))
    fresh.load_state_dict(m.state_dict())
    torch.testing.assert_close(fresh.log_prob(ids, s, act, s1), m.log_prob(ids, s, act, s1))


# ----------------------------------------------------------------------------------------- the pipeline


def _trainer(algo: str, family: str = "point-robot-far", **extra: str) -> Trainer:
    cfg = apply_overrides(make_config(family, algo=algo), {**TINY, "device": "cpu", **extra})
    tr = Trainer.create(cfg)
    tr.collect_iteration()
    return tr


def _same(a, b) -> bool:
    """Deep equality of strategy states (dicts, numpy arrays and tensors with NaNs equal, scalars)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


def test_a_fresh_strategy_reads_the_agents_discount_and_scale_and_starts_empty():
    tr = _trainer("drat", **{"agent.discount": "0.9", "agent.reward_scale": "3", "relabel.rho_d_floor_init": "0.25"})
    s = tr.relabeler
    assert (s.gamma, s.reward_scale) == (0.9, 3.0)
    n = len(tr.split.train)
    want = {
        "cache": np.zeros((0, n)),
        "shared_reward": None,
        "steps": 0,
        "epoch": -1,
        "selection": None,
        "floor": 0.25,
        "var_sum": 0.0,
        "var_count": 0,
        "heldout_nll": np.full(n, np.nan),
    }
    state = s.state_dict()
    assert _same({k: v for k, v in state.items() if k != "model"}, want)


def test_transfer_diagnostics_and_no_transfer_below_two_tasks():
    """n_transferred is the selection's size and transfer_share the receiving slots' share of the RL rows; with
    episodes of one task only there is nothing to transfer: zeros, NaN percentile, PEARL's batch."""
    tr = _trainer("drat", **{"relabel.mix_ratio": "0.5", "reward.rl": "dense"})
    s = tr.relabeler
    ids = np.array([0, 1, 2, 3, 0])
    batch, info = s.sample(ids, np.random.default_rng(4), 0)
    b = tr.cfg.collect.batch_size
    receiving = np.isin(ids, s.selection.target).sum()
    assert info["relabel/n_transferred"] == float(s.selection.target.size)
    assert info["relabel/transfer_share"] == pytest.approx(receiving * round(0.5 * b) / (ids.size * b))
    assert info["relabel/selection_top_return"] == 0.0 and 0.0 <= info["relabel/air_percentile"] <= 1.0
    assert batch.relabeled.dtype == np.bool_ and not batch.relabeled.any()
    np.testing.assert_array_equal(batch.tasks, tr.split.train[ids])

    lone = _trainer("drat", **{"relabel.mix_ratio": "0.5"})
    lone.rl_buffer.clear(np.arange(1, len(lone.split.train)))
    pearl = _trainer("pearl")
    pearl.rl_buffer.clear(np.arange(1, len(pearl.split.train)))
    got, info = lone.relabeler.sample(np.array([0, 0]), np.random.default_rng(5), 0)
    ref, _ = pearl.relabeler.sample(np.array([0, 0]), np.random.default_rng(5), 0)
    assert lone.relabeler.selection is None
    assert info["relabel/n_transferred"] == 0.0 and info["relabel/transfer_share"] == 0.0
    assert math.isnan(info["relabel/air_percentile"]) and math.isnan(info["relabel/selection_top_return"])
    assert got.relabeled.dtype == np.bool_ and got.relabeled.tolist() == [False, False]
    np.testing.assert_array_equal(got.tasks, lone.split.train[[0, 0]])
    np.testing.assert_array_equal(got.rl.obs, ref.rl.obs)


def test_forced_top_return_on_tasks_with_different_rewards_relabels_the_rows():
    """selection = top_return where every task's reward differs: the transferred rows still carry the slot task's
    reward (recomputed by the family), and the selection is reported as top-return."""
    tr = _trainer("drat", **{"relabel.mix_ratio": "0.5", "reward.rl": "dense", "relabel.selection": "top_return"})
    ids = np.array([0, 1, 2, 3])
    batch, info = tr.relabeler.sample(ids, np.random.default_rng(6), 0)
    assert tr.relabeler.shared_reward is False and info["relabel/selection_top_return"] == 1.0
    assert math.isnan(info["relabel/air_percentile"])
    got = batch.rl
    want = tr.family.reward(tr.split.train[ids][:, None], got.obs, got.action, got.next_obs, "dense")
    np.testing.assert_allclose(got.reward, want, atol=1e-6)


def test_transferred_rows_cover_the_valid_steps_of_the_slots_trajectories():
    """Each transferred row is a valid step of a trajectory targeted at the slot's task, read at its own step (the
    reward is that step's relabelled reward), and over many draws every valid step of those trajectories shows up
    (with trajectories of unequal lengths)."""
    over = {"relabel.mix_ratio": "1", "reward.rl": "dense", "collect.batch_size": "64", "relabel.select_every": "1000"}
    tr = _trainer("air", **over)
    s = tr.relabeler
    ids = np.arange(4)
    s.sample(ids, np.random.default_rng(99), 0)
    # trajectories that ended early (a prefix of valid steps), so that a wrong step index reads padding
    for m, n_valid in enumerate([13, 7, 11, 9][: s.selection.target.size]):
        s.selection.valid[m, n_valid:] = False
    seen: set[tuple[int, int]] = set()
    for k in range(12):
        batch, _ = s.sample(ids, np.random.default_rng(k), 0)
        sel = s.selection
        lookup = {
            (sel.batch.obs[m, t].tobytes(), sel.batch.action[m, t].tobytes()): (m, t)
            for m in range(sel.target.size)
            for t in range(sel.valid.shape[1])
            if sel.valid[m, t]
        }
        for i, task in enumerate(ids):
            if not (sel.target == task).any():
                continue
            for j in range(64):
                m, t = lookup[(batch.rl.obs[i, j].tobytes(), batch.rl.action[i, j].tobytes())]
                assert sel.target[m] == task
                assert batch.rl.reward[i, j] == sel.batch.reward[m, t]
                np.testing.assert_array_equal(batch.rl.next_obs[i, j], sel.batch.next_obs[m, t])
                seen.add((m, t))
    targeted = np.isin(sel.target, ids)
    want = {(m, t) for m in np.flatnonzero(targeted) for t in np.flatnonzero(sel.valid[m])}
    assert seen == want


def test_selection_schedule_and_state_round_trip():
    """select_every = 3: a new selection at steps 0 and 3 only; the epoch follows the iteration. A fresh strategy
    given the state (and the same RNG state) holds the same state and draws the same next batch."""
    over = {"relabel.mix_ratio": "0.5", "reward.rl": "dense", "relabel.select_every": "3"}
    s = _trainer("drat", **over).relabeler
    ids = np.array([0, 1, 2, 3])
    s.sample(ids, np.random.default_rng(1), 0)
    first = s.selection
    assert first is not None and s.epoch == 0
    for _ in range(2):
        s.sample(ids, np.random.default_rng(2), 0)
        assert s.selection is first
    s.sample(ids, np.random.default_rng(2), 1)
    assert s.selection is not first and s.steps == 4 and s.epoch == 1
    state = s.state_dict()
    assert state["steps"] == 4 and state["epoch"] == 1 and set(state["selection"]) == {
        "batch", "valid", "source", "target", "mc"}  # fmt: skip
    other = _trainer("drat", **over).relabeler
    other.load_state_dict(copy.deepcopy(state))
    assert _same(other.state_dict(), state)
    assert other.selection.batch.obs.dtype == s.selection.batch.obs.dtype
    other.rng.bit_generator.state = copy.deepcopy(s.rng.bit_generator.state)
    other.ctx.torch_rng.set_state(s.ctx.torch_rng.get_state())  # the latents' draws
    for it in (1, 2):  # a step within the selection, then a new epoch and a new selection
        a, ia = s.sample(ids, np.random.default_rng(3), it)
        b, ib = other.sample(ids, np.random.default_rng(3), it)
        for f in ("obs", "action", "reward", "next_obs", "terminated", "bootstrap"):
            np.testing.assert_array_equal(getattr(a.rl, f), getattr(b.rl, f), err_msg=f)
        assert _same(ia, ib)
    assert _same(other.state_dict(), s.state_dict())


@pytest.mark.parametrize("algo", ["drat", "ist", "air"])
def test_own_rows_keep_pearls_target_and_transferred_rows_are_relabelled(algo):
    """A meta-batch: the own-task rows are exactly PEARL's draw (same stream) with no bootstrap; the transferred
    rows are another task's transitions with rewards recomputed under the slot's task, and (DRaT, IST) a finite
    bootstrap. The context is PEARL's own-task context."""
    tr = _trainer(algo, **{"relabel.mix_ratio": "0.5", "reward.rl": "dense"})  # dense: every task's reward differs
    pearl = _trainer("pearl", **{"reward.rl": "dense"})
    ids = np.array([0, 1, 2, 3])
    batch, info = tr.relabeler.sample(ids, np.random.default_rng(5), 0)
    ref, _ = pearl.relabeler.sample(ids, np.random.default_rng(5), 0)
    n_mix = tr.cfg.collect.batch_size // 2
    got = batch.rl
    recv = np.flatnonzero(~np.all(got.obs == ref.rl.obs, axis=(1, 2)))
    assert recv.size and info["relabel/n_transferred"] > 0
    np.testing.assert_array_equal(got.obs[:, n_mix:], ref.rl.obs[:, n_mix:])
    np.testing.assert_array_equal(batch.context.obs, ref.context.obs)
    tasks = tr.split.train[ids]
    want = tr.family.reward(tasks[:, None], got.obs, got.action, got.next_obs, tr.cfg.reward.rl)
    np.testing.assert_allclose(got.reward, want, atol=1e-6)
    if algo == "air":
        assert got.bootstrap is None
    else:
        assert np.isnan(got.bootstrap[:, n_mix:]).all()
        assert np.isfinite(got.bootstrap[recv, :n_mix]).all()
        assert np.isnan(got.bootstrap[np.setdiff1d(ids, recv)]).all()
        assert all(k.startswith("relabel/") for k in info)


def test_nothing_transferred_is_pearl(tmp_path):
    """mix_ratio = 0: every PEARL column of progress.csv is identical to PEARL's run (the strategy's selection and
    its model use streams of their own)."""
    base = {**TINY, "reward.rl": "sparse", "reward.context": "sparse", "reward.eval": "sparse", "tensorboard": "false"}
    train(apply_overrides(make_config("point-robot", algo="pearl"), base), run_dir=tmp_path / "p", quiet=True)
    cfg = apply_overrides(make_config("point-robot", algo="drat"), {**base, "relabel.mix_ratio": "0"})
    train(cfg, run_dir=tmp_path / "d", quiet=True)
    rows = {}
    for name in ("p", "d"):
        with (tmp_path / name / "progress.csv").open() as f:
            rows[name] = list(csv.DictReader(f))
    keys = [k for k in rows["p"][0] if not k.startswith("time/")]
    assert [{k: r[k] for k in keys} for r in rows["p"]] == [{k: r[k] for k in keys} for r in rows["d"]]
    assert "relabel/model_nll" in rows["d"][0] and rows["d"][-1]["relabel/model_nll"] != ""


def test_dynamics_only_family_uses_top_return_selection():
    """On the faithful point-robot-params setting (one goal, dense reward) every task's reward is the same, so
    the automatic selection transfers the highest-return trajectories without relabelling."""
    tr = _trainer("drat", "point-robot-params", **{"env.params": '{"fixed_goal": [0.0, 1.0]}'})
    _, info = tr.relabeler.sample(np.array([0, 1]), np.random.default_rng(0), 0)
    assert tr.relabeler.shared_reward is True and info["relabel/selection_top_return"] == 1.0
    tr2 = _trainer("drat", "point-robot-params")
    tr2.relabeler.sample(np.array([0, 1]), np.random.default_rng(0), 0)
    assert tr2.relabeler.shared_reward is False


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("relabel.mix_ratio", "1.5"),
        ("relabel.sigma", "0"),
        ("relabel.log_ratio_max", "-1"),
        ("relabel.select_every", "0"),
        ("relabel.selection", "best"),
        ("relabel.model_hidden", "(0,)"),
    ],
)
def test_bad_settings_are_config_errors(key, value):
    with pytest.raises(ConfigError, match=key.split(".")[1]):
        validate(apply_overrides(make_config("point-robot-far", algo="drat"), {key: value}))


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"relabel.select_every": "0"}, "select_every: must be an integer >= 1, got 0"),
        ({"relabel.air_cache_size": "0"}, "air_cache_size: must be an integer >= 1, got 0"),
        ({"relabel.top_k": "0"}, "top_k: must be an integer >= 1, got 0"),
        ({"relabel.mix_ratio": "1.5"}, "mix_ratio: must be in [0, 1], got 1.5"),
        ({"relabel.sigma": "0"}, "sigma: must be > 0, got 0.0"),
        ({"relabel.log_ratio_min": "0"}, "log_ratio_min, log_ratio_max: need log_ratio_min < 0 <= log_ratio_max, "
                                         f"got 0.0, {math.log(10.0)!r}"),
        ({"relabel.log_ratio_max": "-0.5"}, "log_ratio_min, log_ratio_max: need log_ratio_min < 0 <= "
                                            "log_ratio_max, got -20.0, -0.5"),
        ({"relabel.rho_pi_max": "0"}, "rho_pi_max: must be > 0, got 0.0"),
        ({"relabel.rho_d_max": "0"}, "rho_d_max: must be > 0, got 0.0"),
        ({"relabel.dynamics_ratio": "heads", "relabel.sigma": "0.1"},
         "sigma: only the paper dynamics ratio has a sigma; dynamics_ratio is 'heads', so set sigma = None (got 0.1)"),
        ({"relabel.rho_d_floor_init": "2"}, "rho_d_floor_init: must be in [0, 1], got 2.0"),
        ({"relabel.model_hidden": "(5, 0)"}, "model_hidden[1]: must be > 0, got 0"),
        ({"relabel.model_lr": "0"}, "model_lr: must be > 0, got 0.0"),
        ({"relabel.model_batch_size": "0"}, "model_batch_size: must be >= 1, got 0"),
        ({"relabel.model_holdout_every": "0"}, "model_holdout_every: must be >= 1, got 0"),
    ],
)  # fmt: skip
def test_bad_settings_name_the_setting_and_value(over, message):
    with pytest.raises(ConfigError) as err:
        validate(apply_overrides(make_config("point-robot-far", algo="drat"), over))
    assert str(err.value) == "relabel." + message


def test_the_configs_own_checks_of_choices():
    """The config layer refuses unknown choices first; the strategy config's own check says the same, and takes
    every documented choice."""
    for selection in ("auto", "air", "top_return"):
        for behaviour in ("stored", "current"):
            drat_mod.DRaTConfig(selection=selection, behaviour=behaviour).check()
    with pytest.raises(ConfigError, match=r"^selection: must be auto, air or top_return, got 'best'$"):
        drat_mod.DRaTConfig(selection="best").check()  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^behaviour: must be stored or current, got 'x'$"):
        drat_mod.DRaTConfig(behaviour="x").check()  # type: ignore[arg-type]
    for ratio in ("paper", "heads"):
        drat_mod.DRaTConfig(dynamics_ratio=ratio).check()
    with pytest.raises(ConfigError, match=r"^dynamics_ratio: must be paper or heads, got 'x'$"):
        drat_mod.DRaTConfig(dynamics_ratio="x").check()  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^top_k: must be an integer >= 1, got True$"):
        drat_mod.DRaTConfig(top_k=True).check()


def test_settings_at_their_bounds_are_valid():
    """log_ratio_max may be 0 and any value in (0, 1); mix_ratio and the floor may be 0 or 1; the model's batch
    size and hold-out period may be 1."""
    for over in (
        {"relabel.log_ratio_max": "0"},
        {"relabel.model_batch_size": "1", "relabel.model_holdout_every": "1"},
        {"relabel.log_ratio_max": "0.5"},
        {"relabel.mix_ratio": "1", "relabel.rho_d_floor_init": "1"},
        {"relabel.mix_ratio": "0", "relabel.rho_d_floor_init": "0", "relabel.log_ratio_min": "-0.1"},
    ):
        validate(apply_overrides(make_config("point-robot-far", algo="drat"), over))


def test_floor_statistics_keep_clip_and_drop_by_hand():
    """Eq. 10's values enter rho_d^l clipped to [0, 1]; padded, terminal, non-finite and V~(s') ~ 0 steps are
    dropped. Kept here: 0.5, -2 -> 0, 4 -> 1 (mean 0.5)."""
    rv = torch.tensor([[0.5, -2.0, 4.0, float("nan"), 0.7, 0.9, 0.2]])
    vt = torch.tensor([[1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]])
    valid = torch.tensor([[True, True, True, True, True, True, False]])
    done = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    total, count = floor_statistics(rv, vt, valid, done)
    assert (total, count) == (pytest.approx(1.5), 3)


def test_transferred_rows_bootstrap_from_the_next_step_and_weights_are_floored(monkeypatch):
    """Plumbing of the mixing: ``backward_targets`` is replaced by a stub whose column t of pair p is
    1000 p + t, so every transferred row says which pair and which step's bootstrap it got; that row must be
    step t - 1 of the pair's trajectory (bootstrap = V~(s_{t+1})), in the pair's slot. The stub also records the
    dynamics weights: at least the floor everywhere, the model's ratio above it, rewards scaled."""
    tr = _trainer("drat-trunc", **{"relabel.mix_ratio": "0.5", "relabel.select_every": "1000", "reward.rl": "dense"})
    strat = tr.relabeler
    ids = np.array([0, 1, 2, 3, 0])
    strat.sample(ids, np.random.default_rng(3), 0)  # selects; later calls keep this selection
    sel = strat.selection
    pairs = [(s, m) for s in range(len(ids)) for m in np.flatnonzero(sel.target == ids[s])]
    traj = np.array([m for _, m in pairs])
    heads = torch.as_tensor(ids[[s for s, _ in pairs]])
    obs, act, nxt = (torch.as_tensor(getattr(sel.batch, k)[traj]) for k in ("obs", "action", "next_obs"))
    with torch.no_grad():
        pred = strat.model.net.predict(heads, obs, act)
    zsq = (((nxt - pred.mean) / pred.log_std.exp()) ** 2).numpy()
    ratio = np.exp(-0.5 * zsq.sum(-1) / zsq.shape[-1])  # the model's per-dimension ratio, by hand
    valid = sel.valid[traj]
    floor = float(np.median(ratio[valid]))
    strat.floor = floor
    seen = {}

    def stub(target, v_s, q_sa, tail, reward, rho_pi, rho_d, done, valid, gamma):
        seen.update(reward=reward.clone(), rho_d=rho_d.clone(), rho_pi=rho_pi.clone(), valid=valid.clone())
        p, length = reward.shape
        return (1000.0 * torch.arange(p)[:, None] + torch.arange(length + 1)[None, :]).to(reward.dtype)

    monkeypatch.setattr(drat_mod, "backward_targets", stub)
    batch, info = strat.sample(ids, np.random.default_rng(4), 0)
    boot = batch.rl.bootstrap
    rows = np.argwhere(np.isfinite(boot))
    assert rows.size
    for s, b in rows:
        p, t1 = divmod(int(round(boot[s, b])), 1000)
        slot, m = pairs[p]
        assert slot == s
        np.testing.assert_array_equal(batch.rl.obs[s, b], sel.batch.obs[m, t1 - 1])
        np.testing.assert_array_equal(batch.rl.next_obs[s, b], sel.batch.next_obs[m, t1 - 1])
    # the policy weight is truncated at rho_pi_max = 1 (the premise: some ratios are above it)
    assert info["relabel/rho_pi_truncated"] > 0
    assert (seen["rho_pi"][seen["valid"]] <= 1.0).all()
    # the weights: the model's ratio, floored
    np.testing.assert_allclose(seen["rho_d"].numpy()[valid], np.maximum(ratio, floor)[valid], rtol=1e-5)
    assert (ratio[valid] < floor).any()
    np.testing.assert_allclose(seen["reward"].numpy(), tr.cfg.agent.reward_scale * sel.batch.reward[traj], rtol=1e-6)


def test_current_behaviour_policy_option_gives_finite_targets():
    """``relabel.behaviour=current`` re-evaluates mu with a latent from the source task's context: the targets stay
    finite and differ from the stored-density ones (same streams otherwise)."""
    boots = {}
    for behaviour in ("stored", "current"):
        tr = _trainer("drat", **{"relabel.behaviour": behaviour, "reward.rl": "dense"})
        batch, _ = tr.relabeler.sample(np.array([0, 1, 2, 3]), np.random.default_rng(5), 0)
        boots[behaviour] = batch.rl.bootstrap
    given = np.isfinite(boots["stored"])
    assert given.any() and np.array_equal(given, np.isfinite(boots["current"]))
    assert not np.allclose(boots["stored"][given], boots["current"][given])


def test_running_norm_folds_batches_into_the_moments_of_their_union():
    from metarelabel.models.dynamics import RunningNorm

    rng = np.random.default_rng(3)
    a, b = rng.normal(2.0, 1.0, (7, 3)), rng.normal(-1.0, 3.0, (5, 3))
    norm = RunningNorm(3)
    norm.update(torch.as_tensor(a))
    norm.update(torch.as_tensor(b))
    both = np.concatenate([a, b])
    np.testing.assert_allclose(norm.mean.numpy(), both.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), both.var(0), rtol=1e-5)


def test_running_norm_folds_in_a_single_row_and_skips_an_empty_batch():
    """Chan's update with one-row batches: {1, 3} and {3, -1} per dimension, mean (2, 1), population variance
    (1, 4); an empty batch changes nothing."""
    from metarelabel.models.dynamics import RunningNorm

    norm = RunningNorm(2)
    norm.update(torch.tensor([[1.0, 3.0]]))
    assert float(norm.count) == 1.0
    torch.testing.assert_close(norm.mean, torch.tensor([1.0, 3.0]))
    torch.testing.assert_close(norm.var, torch.tensor([0.0, 0.0]))
    norm.update(torch.zeros(0, 2))
    assert float(norm.count) == 1.0
    torch.testing.assert_close(norm.mean, torch.tensor([1.0, 3.0]))
    norm.update(torch.tensor([[3.0, -1.0]]))
    assert float(norm.count) == 2.0
    torch.testing.assert_close(norm.mean, torch.tensor([2.0, 1.0]))
    torch.testing.assert_close(norm.var, torch.tensor([1.0, 4.0]))


def test_per_task_nll_is_each_tasks_mean_over_its_kept_rows_and_nan_without_any():
    """Heads [2, 0, 1, 2]: one kept row (its own -log p, not halved), no kept row (NaN), two and four kept rows;
    -log p by hand from the prediction's mean and log-std (a diagonal Gaussian summed over the state dims)."""
    d = 2
    m = TaskDynamicsModel(3, d, 1, (8,), 1e-2, torch.device("cpu"), torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(3)
    obs, act, nxt = (torch.randn(4, 4, k, generator=g) for k in (d, 1, d))
    with torch.no_grad():
        m.net.out_norm.update(nxt - obs)
    ids = torch.tensor([2, 0, 1, 2])
    mask = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    with torch.no_grad():
        pred = m.net.predict(ids, obs, act)
    mu, ls, x = (t.double().numpy() for t in (pred.mean, pred.log_std, nxt))
    nll = (0.5 * ((x - mu) / np.exp(ls)) ** 2 + ls + 0.5 * np.log(2 * np.pi)).sum(-1)  # [T, B]
    want = [nll[0, 2], np.nan, (nll[2, 0] + nll[2, 3]) / 2, nll[3].mean()]
    got = m.per_task_nll(ids, obs, act, nxt, mask)
    assert got.shape == (4,)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5)


def test_dynamics_losses_ignore_masked_rows():
    """Masked rows (here huge garbage) change neither the training NLL nor the per-task held-out NLL."""
    d = 2
    m = TaskDynamicsModel(2, d, 1, (8,), 1e-2, torch.device("cpu"), torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    obs, act, nxt = (
        torch.randn(2, 6, d, generator=g),
        torch.randn(2, 6, 1, generator=g),
        torch.randn(2, 6, d, generator=g),
    )
    m.net.in_norm.update(torch.cat([obs, act], -1))
    m.net.out_norm.update(nxt - obs)
    mask = torch.ones(2, 6)
    mask[:, 4:] = 0.0
    bad = [x.clone() for x in (obs, act, nxt)]
    for x in bad:
        x[:, 4:] = 1e3
    ids = torch.arange(2)
    with torch.no_grad():
        got = m.net.nll(ids, *bad, mask)
        want = m.net.nll(ids, obs[:, :4], act[:, :4], nxt[:, :4])
    torch.testing.assert_close(got, want)
    lp = m.log_prob(ids, obs, act, nxt).numpy()  # [T, B]
    per_task = m.per_task_nll(
        ids, *[torch.cat([x[:, :4], y[:, 4:]], 1) for x, y in zip((obs, act, nxt), bad, strict=True)], mask
    )
    np.testing.assert_allclose(per_task.numpy(), -lp[:, :4].mean(1), rtol=1e-5)


def test_dynamics_net_forward_prediction_and_loss_match_numpy():
    """The whole model by hand in NumPy, with non-trivial normalisers (one input dimension of variance 0, so the
    normaliser's eps 1e-6 matters), bounds away from their initial values, and a mask with a single kept row."""
    from metarelabel.models.dynamics import TaskDynamicsNet

    d_obs, d_act, hid = 2, 1, 5
    net = TaskDynamicsNet(3, d_obs, d_act, (hid,), torch.Generator().manual_seed(4))
    rng = np.random.default_rng(7)
    with torch.no_grad():
        net.in_norm.mean.copy_(torch.tensor([0.5, -1.0, 2.0]))
        net.in_norm.var.copy_(torch.tensor([4.0, 0.0, 0.25]))
        net.out_norm.mean.copy_(torch.tensor([0.3, -0.2]))
        net.out_norm.var.copy_(torch.tensor([0.5, 2.0]))
        net.max_logvar.copy_(torch.tensor([0.2, 0.7]))
        net.min_logvar.copy_(torch.tensor([-3.0, -1.5]))
        net.head_w.copy_(torch.as_tensor(rng.normal(size=(3, hid, 2 * d_obs)), dtype=torch.float32))
        net.head_b.copy_(torch.as_tensor(rng.normal(size=(3, 1, 2 * d_obs)), dtype=torch.float32))
    ids = torch.tensor([2, 0])
    obs, act, nxt = (torch.as_tensor(rng.normal(size=(2, 4, k)), dtype=torch.float32) for k in (d_obs, d_act, d_obs))
    with torch.no_grad():  # the variance-0 input dimension stays within 1e-3 of its mean (x of order 1)
        obs[..., 1] = -1.0 + 1e-3 * torch.as_tensor(rng.normal(size=(2, 4)), dtype=torch.float32)
    w, b = net.trunk[0].weight.detach().double().numpy(), net.trunk[0].bias.detach().double().numpy()
    hw, hb = net.head_w.detach().double().numpy(), net.head_b.detach().double().numpy()
    o, a, s1 = (x.double().numpy() for x in (obs, act, nxt))
    mx, mn = np.array([0.2, 0.7]), np.array([-3.0, -1.5])

    def softplus(x):
        return np.logaddexp(0.0, x)

    x = (np.concatenate([o, a], -1) - [0.5, -1.0, 2.0]) / np.sqrt(np.array([4.0, 0.0, 0.25]) + 1e-6)
    h = x @ w.T + b
    h = h / (1 + np.exp(-h))  # SiLU
    out = np.stack([h[i] @ hw[t] + hb[t] for i, t in enumerate([2, 0])])
    mean, lv = out[..., :d_obs], out[..., d_obs:]
    lv = mx - softplus(mx - lv)
    lv = mn + softplus(lv - mn)
    sd = np.sqrt(np.array([0.5, 2.0]) + 1e-6)
    pred = net.predict(ids, obs, act)
    np.testing.assert_allclose(pred.mean.detach().numpy(), o + [0.3, -0.2] + mean * sd, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pred.log_std.detach().numpy(), 0.5 * lv + np.log(sd), rtol=1e-4, atol=1e-5)
    target = (s1 - o - [0.3, -0.2]) / sd
    per_row = (0.5 * (target - mean) ** 2 * np.exp(-lv) + 0.5 * lv).sum(-1)
    penalty = 0.01 * (mx.sum() - mn.sum())
    assert float(net.nll(ids, obs, act, nxt).detach()) == pytest.approx(per_row.mean() + penalty, rel=1e-4)
    one = torch.zeros(2, 4)
    one[1, 2] = 1.0
    assert float(net.nll(ids, obs, act, nxt, one).detach()) == pytest.approx(per_row[1, 2] + penalty, rel=1e-4)


def test_dynamics_model_init_and_train_step_fold_in_only_the_kept_rows():
    from metarelabel.models.dynamics import TaskDynamicsNet

    torch.manual_seed(0)
    m = TaskDynamicsModel(2, 3, 2, (40, 30), 1e-3, torch.device("cpu"), torch.Generator().manual_seed(5))
    torch.manual_seed(1)  # the global RNG plays no part: the same generator seed gives the same weights
    same = TaskDynamicsNet(2, 3, 2, (40, 30), torch.Generator().manual_seed(5))
    for p, q in zip(m.net.parameters(), same.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    assert m.device == torch.device("cpu") and m.steps == 0
    for lin, fan_in in zip(m.net.trunk, (5, 40), strict=True):  # U(-1/sqrt(fan_in), 1/sqrt(fan_in)), bias 0
        wt = lin.weight.detach()
        assert 0.95 / math.sqrt(fan_in) < wt.max() <= 1 / math.sqrt(fan_in)
        assert -1 / math.sqrt(fan_in) <= wt.min() < -0.95 / math.sqrt(fan_in)
        assert torch.all(lin.bias == 0)
    hw = m.net.head_w.detach()
    assert 0.95 / math.sqrt(30) < hw.max() <= 1 / math.sqrt(30) and -1 / math.sqrt(30) <= hw.min() < -0.95 / math.sqrt(
        30
    )
    assert torch.all(m.net.max_logvar == 0.5) and torch.all(m.net.min_logvar == -10.0)

    g = torch.Generator().manual_seed(2)
    obs, act, nxt = (
        torch.randn(2, 6, 3, generator=g),
        torch.randn(2, 6, 2, generator=g),
        torch.randn(2, 6, 3, generator=g),
    )
    mask = torch.ones(2, 6)
    mask[0, 4:] = 0.0
    mask[1, :2] = 0.0
    keep = mask.bool().numpy()
    x = torch.cat([obs, act], -1).numpy()[keep]
    dd = (nxt - obs).numpy()[keep]
    before = copy.deepcopy(m.net)
    loss = m.train_step(torch.arange(2), obs, act, nxt, mask)
    assert m.steps == 1
    np.testing.assert_allclose(m.net.in_norm.mean.numpy(), x.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m.net.in_norm.var.numpy(), x.var(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m.net.out_norm.mean.numpy(), dd.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m.net.out_norm.var.numpy(), dd.var(0), rtol=1e-5, atol=1e-6)
    before.in_norm.load_state_dict(m.net.in_norm.state_dict())
    before.out_norm.load_state_dict(m.net.out_norm.state_dict())
    with torch.no_grad():
        want = before.nll(torch.arange(2), obs, act, nxt, mask)
    assert loss == pytest.approx(float(want), rel=1e-6)
    m.train_step(torch.arange(2), obs, act, nxt)
    assert m.steps == 2


# ----------------------------------------------------------------------------------------- selection and model data


def test_rewards_under_covers_every_task_chunk_with_the_steps_and_the_kind():
    """The relabelled rewards ``[C, N, L]`` are computed in chunks of tasks; a batch whose state is a million wide
    (a broadcast view, no memory) makes the chunk 3 tasks, so that 10 tasks take four calls. Every task's rewards
    must be those of a NumPy computation over all tasks at once, from the state, action and next state of each
    step and the given reward kind, stored as float32."""
    c, length, width, n = 2, 3, 1_000_000, 10  # chunk = 2e7 // (2 * 3 * 1e6) = 3
    rng = np.random.default_rng(0)
    first = rng.normal(size=(3, c, length, 1))
    obs, nxt = (np.broadcast_to(x, (c, length, width)) for x in (first[0], first[1]))
    act = first[2]
    tasks = rng.normal(size=(n, 2))

    def reward_fn(t, o, a, s1, kind):
        # o, a, s1: [C, 1, L, .]; t: [1, chunk, 1, task_dim]
        return t[..., 0] + 10.0 * t[..., 1] + o[..., 0] + 3.0 * a[..., 0] + 7.0 * s1[..., 0] + (kind == "sparse")

    stub = SimpleNamespace(ctx=SimpleNamespace(reward_fn=reward_fn))
    batch = SimpleNamespace(reward=np.zeros((c, length), np.float32), obs=obs, action=act, next_obs=nxt)
    got = drat_mod.TrajectoryTransfer._rewards_under(stub, batch, tasks, "sparse")
    want = (
        tasks[None, :, None, 0]
        + 10.0 * tasks[None, :, None, 1]
        + first[0][:, None, :, 0]
        + 3.0 * act[:, None, :, 0]
        + 7.0 * first[1][:, None, :, 0]
        + 1.0
    )
    assert got.dtype == np.float32 and got.shape == (c, n, length)
    np.testing.assert_array_equal(got, want.astype(np.float32))


def _as_episodes(batch, valid, kinds, rewards=None) -> Episodes:
    """Stored episodes (``sample_episodes``' padded rows) back as collected episodes with the given valid prefix,
    the given rewards (default zero), cut by the time limit at their last valid step."""
    last = np.arange(valid.shape[1])[None, :] == valid.sum(1)[:, None] - 1
    return Episodes(
        obs=batch.obs,
        action=batch.action,
        pre_tanh=batch.pre_tanh,
        rewards=rewards or {k: np.zeros(valid.shape, np.float32) for k in kinds},
        next_obs=batch.next_obs,
        terminated=np.zeros(valid.shape, bool),
        truncated=last,
        log_prob=batch.log_prob,
        success=np.zeros(valid.shape, bool),
        valid=valid,
    )


def test_selection_takes_every_task_with_a_whole_episode_and_pads_to_the_horizon(monkeypatch):
    """Candidates come from every task holding at least one whole episode (here tasks 1 and 3 with one episode
    each), two such tasks are enough for a selection, and the trajectories are padded to the family's horizon
    (here set above the stored episodes' length: the valid steps are the episodes' prefix, the padding has zero
    reward)."""
    tr = _trainer("air", **{"reward.rl": "dense"})
    s = tr.relabeler
    rl = s.ctx.rl
    eps, valid = rl.sample_episodes(np.array([1, 3]), np.random.default_rng(0), "dense")
    length = int(valid.sum(1).max())
    rl.clear(np.arange(len(tr.split.train)))
    n_valid = valid.sum(1)
    rl.add(np.array([1, 3]), _as_episodes(eps, valid, rl.reward_kinds))
    assert rl.episode_counts.tolist() == [0, 1, 0, 1]
    monkeypatch.setattr(tr.family, "horizon", length + 5)
    s.sample(np.array([1, 3]), np.random.default_rng(1), 0)
    sel = s.selection
    assert sel is not None
    assert sorted(sel.source.tolist()) == [1, 3] and (sel.target != sel.source).all()
    assert sel.valid.shape == (2, length + 5) and sel.batch.obs.shape[1] == length + 5
    assert [int(sel.valid[m].sum()) for m in range(2)] == [int(n_valid[[1, 3].index(k)]) for k in sel.source]
    assert (sel.batch.reward[~sel.valid] == 0).all()  # padded steps carry no reward


def test_top_return_selection_reads_the_rl_batchs_reward_kind():
    """Tasks sharing their reward (one goal): the selected trajectories keep their stored reward, of the RL
    batch's kind (here sparse, which differs from the dense one on these steps)."""
    tr = _trainer("drat", "point-robot-params", **{"env.params": '{"fixed_goal": [0.0, 1.0]}', "reward.rl": "sparse"})
    s = tr.relabeler
    s.sample(np.array([0, 1]), np.random.default_rng(0), 0)
    sel = s.selection
    assert s.shared_reward is True and sel is not None
    b = sel.batch
    tasks = tr.split.train[sel.target][:, None]
    sparse = tr.family.reward(tasks, b.obs, b.action, b.next_obs, "sparse") * sel.valid
    dense = tr.family.reward(tasks, b.obs, b.action, b.next_obs, "dense") * sel.valid
    assert not np.allclose(sparse, dense)
    np.testing.assert_allclose(b.reward, sparse, atol=1e-6)


def test_a_state_without_selection_restores_as_such():
    """A fresh strategy's state (no selection yet) loads into another strategy: same state, still no selection."""
    a = _trainer("drat").relabeler
    b = _trainer("drat").relabeler
    b.sample(np.array([0, 1]), np.random.default_rng(0), 0)
    assert b.selection is not None
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    assert b.selection is None
    assert _same({k: v for k, v in b.state_dict().items() if k != "model"}, {
        k: v for k, v in a.state_dict().items() if k != "model"})  # fmt: skip


def test_new_epoch_sets_the_floor_to_the_mean_of_the_last_epochs_values_and_resets_them():
    """rho_d^l is the mean of the previous epoch's collected values (sum / count), kept when none were collected;
    the sums restart at zero. With no model step yet there is no held-out NLL."""
    s = _trainer("drat", **{"relabel.rho_d_floor_init": "0.125"}).relabeler
    for (total, count), want in [((0.0, 0), 0.125), ((0.6, 2), 0.3), ((0.4, 1), 0.4), ((0.0, 0), 0.4)]:
        s.var_sum, s.var_count = total, count
        info = s._new_epoch(0)
        assert info == {"relabel/rho_d_floor": pytest.approx(want)} and s.floor == pytest.approx(want)
        assert (s.var_sum, s.var_count) == (0.0, 0)
    assert np.isnan(s.heldout_nll).all() and s.model.steps == 0


def _rows_by_hand(s, task_ids, n, rng):
    """The own-task rows the strategy's dynamics model sees: ``n`` uniform draws per task from the RL replay
    (the same stream) and which of them come from a held-out episode (serial number a multiple of the setting)."""
    rl = s.ctx.rl
    slots = rl.sample_indices(task_ids, n, rng)
    tr = rl.gather(task_ids, slots, "dense")
    held = rl.gather_field("ep_id", task_ids, slots) % s.cfg.model_holdout_every == 0
    return tr, held


def test_fit_trains_on_the_slots_own_rows_outside_the_held_out_episodes():
    """One model step per gradient step on ``model_batch_size`` own-task rows per slot, the rows of held-out
    episodes (every 2nd here) masked out: the same step by hand on a copy of the model gives the same loss and
    weights."""
    s = _trainer("drat", **{"relabel.model_holdout_every": "2", "relabel.model_batch_size": "64"}).relabeler
    ids = np.array([1, 3, 1])
    ref = copy.deepcopy(s.model)
    rng = copy.deepcopy(s.rng)
    info = s.fit(SimpleNamespace(task_ids=ids), 0)
    tr, held = _rows_by_hand(s, ids, 64, rng)
    assert held.any() and (~held).any()  # the premise: both kinds of rows are drawn
    want = ref.train_step(*(torch.as_tensor(x) for x in (ids, tr.obs, tr.action, tr.next_obs, ~held)))
    assert info == {"relabel/model_nll": pytest.approx(want, rel=1e-6)}
    for p, q in zip(s.model.net.parameters(), ref.net.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    torch.testing.assert_close(s.model.net.in_norm.mean, ref.net.in_norm.mean)


def test_held_out_nll_per_task_by_hand():
    """At a new epoch after a model step: per task with stored rows, the mean -log p(s' | s, a) over the held-out
    rows among 4 * model_batch_size own draws (NaN for a task with none); the diagnostics are its NaN-mean and
    NaN-max. Task 2 is emptied, task 0 holds a single one-step episode (serial 0, held out)."""
    s = _trainer("drat", **{"relabel.model_holdout_every": "2", "relabel.model_batch_size": "16"}).relabeler
    rl = s.ctx.rl
    s.fit(SimpleNamespace(task_ids=np.array([1, 3])), 0)
    one, one_valid = rl.sample_episodes(np.array([0]), np.random.default_rng(0), "dense")
    rl.clear(np.array([0, 2]))
    rl.add(np.array([0]), _as_episodes(one, one_valid & (np.arange(one_valid.shape[1]) < 1), rl.reward_kinds))
    assert rl.sizes.tolist()[:3] == [1, 100, 0]
    rng = copy.deepcopy(s.rng)
    info = s._new_epoch(1)
    have = np.array([0, 1, 3])
    tr, held = _rows_by_hand(s, have, 64, rng)
    lp = s.model.log_prob(*(torch.as_tensor(x) for x in (have, tr.obs, tr.action, tr.next_obs))).numpy()
    want = np.full(4, np.nan)
    want[have] = [-lp[i][held[i]].mean() if held[i].any() else np.nan for i in range(3)]
    assert held[0].all() and held[1].any() and not held[1].all()
    np.testing.assert_allclose(s.heldout_nll, want, rtol=1e-5)
    assert info["relabel/model_nll_heldout"] == pytest.approx(np.nanmean(want), rel=1e-5)
    assert info["relabel/model_nll_heldout_max"] == pytest.approx(np.nanmax(want), rel=1e-5)


def test_held_out_nll_with_a_single_task_and_after_one_model_step():
    """A single task with data still gets its held-out NLL (the others NaN), from the first model step on."""
    s = _trainer("drat", **{"relabel.model_holdout_every": "2", "relabel.model_batch_size": "16"}).relabeler
    rl = s.ctx.rl
    rl.clear(np.array([0, 2, 3]))
    s.fit(SimpleNamespace(task_ids=np.array([1])), 0)
    assert s.model.steps == 1
    rng = copy.deepcopy(s.rng)
    info = s._new_epoch(1)
    tr, held = _rows_by_hand(s, np.array([1]), 64, rng)
    lp = s.model.log_prob(*(torch.as_tensor(x) for x in (np.array([1]), tr.obs, tr.action, tr.next_obs))).numpy()
    want = -lp[0][held[0]].mean()
    assert np.isnan(s.heldout_nll[[0, 2, 3]]).all() and s.heldout_nll[1] == pytest.approx(want, rel=1e-5)
    assert info["relabel/model_nll_heldout"] == pytest.approx(want, rel=1e-5)


# ----------------------------------------------------------------------------------------- mixing by hand

_ROW_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "log_prob", "pre_tanh")


def test_mixed_rows_are_the_uniform_draws_over_the_slots_trajectories_in_index_order():
    """The mixing by hand: a slot whose task is the target of trajectories m_1 < m_2 < ... (index order, also when
    24 trajectories with tied targets are selected; a slot may have one) draws its first ``n_mix`` rows uniformly
    over the valid steps of their concatenation, ``u = floor(U * total)`` with ``U`` from the strategy's stream;
    the other rows and the slots without trajectories are PEARL's draw."""
    over = {
        "relabel.mix_ratio": "0.75",
        "reward.rl": "dense",
        "relabel.select_every": "1000",
        "collect.batch_size": "64",
    }
    s = _trainer("air", **over).relabeler
    s.sample(np.arange(4), np.random.default_rng(0), 0)  # a first selection, kept from now on
    base = s.selection
    rng = np.random.default_rng(1)
    pick = rng.integers(0, base.target.size, 24)  # 24 trajectories from the selected ones, with new targets
    target = rng.integers(0, 2, 24)  # tasks 0 and 1, task 3 one trajectory, task 2 none
    target[7] = 3
    valid = base.valid[pick].copy()
    for m, n_valid in enumerate(rng.integers(1, valid.shape[1] + 1, 24)):
        valid[m, n_valid:] = False
    batch = drat_mod.Transitions(**{k: getattr(base.batch, k)[pick] for k in _ROW_FIELDS})
    s.selection = drat_mod.Selection(batch, valid, base.source[pick], target, np.full(4, np.nan))
    ids = np.array([3, 0, 2, 1, 0])  # slot 0 has a single trajectory, slot 2 none
    stream = copy.deepcopy(s.rng)
    got, info = s.sample(ids, np.random.default_rng(2), 0)
    ref = s.ctx.rl.sample(ids, s.ctx.batch_size, np.random.default_rng(2), "dense")  # PEARL's draw
    n_mix = round(0.75 * s.ctx.batch_size)
    receiving = [i for i, t in enumerate(ids) if (target == t).any()]
    u = stream.random((len(receiving), n_mix))
    want = {k: np.array(getattr(ref, k)) for k in _ROW_FIELDS}
    for r, i in enumerate(receiving):
        steps = [(m, t) for m in np.flatnonzero(target == ids[i]) for t in np.flatnonzero(valid[m])]
        for j in range(n_mix):
            m, t = steps[int(u[r, j] * len(steps))]
            for k in _ROW_FIELDS:
                want[k][i, j] = getattr(batch, k)[m, t]
    for k in _ROW_FIELDS:
        np.testing.assert_array_equal(getattr(got.rl, k), want[k], err_msg=k)
    assert got.rl.bootstrap is None and got.rl.weight is None
    assert info["relabel/n_transferred"] == 24.0
    assert info["relabel/transfer_share"] == pytest.approx(4 * n_mix / (5 * s.ctx.batch_size))


def test_meta_batch_fields_on_every_path():
    """Whatever path ``sample`` takes (no selection, nothing mixed at mix_ratio 0, one mixed row per slot, a single
    receiving slot) the meta-batch holds the requested task ids and their tasks; the bootstrap is float32 and
    given exactly for the mixed rows, and with nothing mixed no target is computed (PEARL's batch)."""

    def pearls(s, ids, seed):
        return standard_batches(s.ctx, ids, np.random.default_rng(seed))

    lone = _trainer("drat")
    lone.rl_buffer.clear(np.arange(1, len(lone.split.train)))
    batch, _ = lone.relabeler.sample(np.array([0, 0]), np.random.default_rng(0), 0)
    assert np.array_equal(batch.task_ids, [0, 0])
    np.testing.assert_array_equal(batch.context.obs, pearls(lone.relabeler, np.array([0, 0]), 0)[1].obs)

    none = _trainer("drat", **{"relabel.mix_ratio": "0", "reward.rl": "dense"})
    ids = np.array([0, 1, 2, 3])
    batch, info = none.relabeler.sample(ids, np.random.default_rng(0), 0)
    assert none.relabeler.selection is not None and info["relabel/n_transferred"] > 0
    assert np.array_equal(batch.task_ids, ids) and np.array_equal(batch.tasks, none.split.train[ids])
    assert batch.rl.bootstrap is None and info["relabel/transfer_share"] == 0.0
    assert batch.relabeled.dtype == np.bool_ and not batch.relabeled.any()
    rl, context = pearls(none.relabeler, ids, 0)
    np.testing.assert_array_equal(batch.rl.obs, rl.obs)
    np.testing.assert_array_equal(batch.context.obs, context.obs)
    assert math.isnan(info["relabel/rho_pi_mean"]) and none.relabeler.var_count == 0

    over = {"relabel.mix_ratio": "0.125", "reward.rl": "dense", "relabel.select_every": "1000"}  # 1 row of 8
    one = _trainer("drat", **over)
    s = one.relabeler
    batch, _ = s.sample(ids, np.random.default_rng(0), 0)
    recv = np.isin(ids, s.selection.target)
    assert recv.any()
    assert batch.rl.bootstrap.dtype == np.float32 and np.array_equal(batch.task_ids, ids)
    given = np.isfinite(batch.rl.bootstrap)
    assert np.array_equal(given[:, 0], recv) and not given[:, 1:].any()
    t = int(s.selection.target[0])
    batch, _ = s.sample(np.array([t]), np.random.default_rng(1), 0)  # a single receiving slot
    assert np.array_equal(batch.task_ids, [t]) and np.isfinite(batch.rl.bootstrap[0, 0])


def test_a_strategy_without_an_agent_falls_back_to_discount_099_and_scale_1():
    """The context's agent is optional (AIR needs none): without one the returns use gamma 0.99 and scale 1."""
    import dataclasses

    tr = _trainer("air", **{"agent.discount": "0.9", "agent.reward_scale": "3"})
    ctx = dataclasses.replace(tr.relabeler.ctx, agent=None)
    s = drat_mod.AIRTransfer(tr.relabeler.cfg, ctx)
    assert (s.gamma, s.reward_scale) == (0.99, 1.0)
    assert (tr.relabeler.gamma, tr.relabeler.reward_scale) == (0.9, 3.0)


def test_the_dynamics_model_is_initialised_from_the_strategys_stream():
    """The model's weights come from a generator seeded with the strategy's first draw ``integers(2**62)``, whatever
    the global torch RNG; it lives on the context's device and steps with the configured learning rate."""
    import dataclasses

    from metarelabel.models.dynamics import TaskDynamicsNet

    tr = _trainer("drat", **{"relabel.model_hidden": "(12,)", "relabel.model_lr": "0.003"})
    ctx = dataclasses.replace(tr.relabeler.ctx, rng=np.random.default_rng(7))
    torch.manual_seed(0)
    s = drat_mod.DoublyRobustTransfer(tr.relabeler.cfg, ctx)
    seed = int(np.random.default_rng(7).integers(2**62))
    torch.manual_seed(1)
    fam = tr.family
    want = TaskDynamicsNet(len(tr.split.train), fam.obs_dim, fam.action_dim, (12,), torch.Generator().manual_seed(seed))
    for p, q in zip(s.model.net.parameters(), want.parameters(), strict=True):
        torch.testing.assert_close(p, q)
    assert s.model.device == ctx.device and s.model.optim.param_groups[0]["lr"] == 0.003


def test_value_error_reference_is_a_receiving_tasks_own_scaled_return():
    """The Monte-Carlo reference of the value-error diagnostic: for every task receiving trajectories, the scaled
    discounted return (RL reward kind, here sparse) of one of its own episodes in the encoder buffer, which here
    holds a single episode per task with known rewards; NaN for the other tasks."""
    tr = _trainer("drat", **{"reward.rl": "sparse", "agent.discount": "0.9", "agent.reward_scale": "3"})
    s = tr.relabeler
    enc = s.ctx.encoder
    n = len(tr.split.train)
    eps, valid = enc.sample_episodes(np.arange(n), np.random.default_rng(0), "dense", max_len=tr.family.horizon)
    valid = valid & (np.arange(valid.shape[1])[None, :] < np.array([20, 13, 7, 17])[:, None])
    rng = np.random.default_rng(1)
    rewards = {k: rng.normal(size=valid.shape).astype(np.float32) for k in enc.reward_kinds}
    enc.clear(np.arange(n))
    enc.add(np.arange(n), _as_episodes(eps, valid, enc.reward_kinds, rewards))
    s.sample(np.arange(n), np.random.default_rng(2), 0)
    sel = s.selection
    want = np.full(n, np.nan)
    recv = np.unique(sel.target)
    disc = 0.9 ** np.arange(valid.shape[1])
    want[recv] = 3.0 * (rewards["sparse"].astype(np.float64) * valid * disc).sum(1)[recv]
    np.testing.assert_allclose(sel.mc, want, rtol=1e-6)


# ------------------------------------------------- the strategy's DR/IS targets on a hand-made selection
#
# A selection of 3 trajectories (valid lengths 4, 2, 1; the second ends at a true terminal, the others at a time
# limit) and three slots, the first two receiving. The agent and the dynamics model are tiny closed forms:
#   z_slot          = sum of the slot's context rewards,
#   log pi(a|s,z)   = pre_tanh[0] + z,
#   Vbar(s, z)      = s0 + 2 s1 + z / 2,
#   Q_k(s, a, z)    = (s0 + a + z, s1 - a + z), Qbar their min,
#   log p_j(s'|s,a) = s'_1 - j, predicted log std -log(2 pi) / 2 per dimension,
# so that log rho_pi and log rho_d are exact binary fractions chosen below (some exactly at the clamp bounds).
# The expected values re-implement docs/drat.md's formulas (Eq. 5, the ratios, the floor's statistics, the
# diagnostics) in float64 NumPy.

LOG_SD = -0.5 * math.log(2 * math.pi)
LO, HI = -4.0, 1.0  # log_ratio_min, log_ratio_max of these tests
HAND_TASK_IDS = np.array([2, 0, 1])  # the slots' tasks
HAND_SLOTS, HAND_TRAJ = np.array([0, 1, 1]), np.array([1, 0, 2])  # pairs: (slot, trajectory)
HAND_CONTEXT_REWARD = np.array([[0.5, 0.5], [-1.0, 0.5], [1.0, 2.0]])  # z = 1, -0.5, (3: not receiving)


def _hand_selection(dtype=np.float64):
    """The selection (rows: trajectories 0, 1, 2) and the latent of each pair, chosen log-ratios in the comments."""
    n_valid = np.array([4, 2, 1])
    valid = np.arange(4)[None, :] < n_valid[:, None]
    target, source = np.array([0, 2, 0]), np.array([1, 0, 2])
    z_of_traj = np.array([-0.5, 1.0, -0.5])  # the latent of the slot receiving each trajectory (pairs above)
    head = target.astype(float)
    # log rho_pi (raw): t0 of traj 0 exactly at LO, t1 exactly at HI (neither clipped), t2 above HI; traj 1: t0
    # below LO; traj 2: exactly 0 (rho_pi = 1, the truncation bound of drat-trunc); padding clipped both ways
    lr_pi = np.array([[-4.0, 1.0, 2.0, -1.0], [-5.0, 0.5, 3.0, -9.0], [0.0, 5.0, -7.0, 0.0]])
    # log rho_d (raw, per dimension): traj 0 at LO, at HI, 0 (rho_d = 1), above HI; traj 1 below LO at t1
    lr_d = np.array([[-4.0, 1.0, 0.0, 2.0], [-0.5, -6.0, 3.0, 3.0], [-1.0, -9.0, 9.0, -9.0]])
    pre = np.zeros((3, 4, 1))
    pre[..., 0] = np.array([[0.25, -0.5, 1.0, 0.75], [0.5, 0.25, -1.0, 0.0], [1.5, 0.0, 0.0, 0.0]])
    log_prob = pre[..., 0] + z_of_traj[:, None] - lr_pi
    nxt = np.zeros((3, 4, 2))
    nxt[..., 0] = np.array([[0.5, -0.25, 1.0, 0.75], [1.25, -0.5, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0]])
    nxt[..., 1] = 2.0 * lr_d + head[:, None]  # log p_j = s'_1 - j, / d = 2
    obs = np.zeros((3, 4, 2))
    obs[:, 0] = [[0.0, 0.5], [1.0, -1.0], [0.25, 0.25]]
    obs[:, 1:] = nxt[:, :-1]  # s_{t+1} of one step is s_t of the next
    action = np.array([[0.5, -1.0, 0.25, 1.0], [-0.5, 0.75, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])[..., None]
    reward = np.array([[0.5, -1.0, 2.0, 0.25], [1.5, 3.0, 0.0, 0.0], [-2.0, 0.0, 0.0, 0.0]])
    terminated = np.zeros((3, 4))
    terminated[1, 1] = 1.0
    truncated = np.zeros((3, 4))
    truncated[0, 3] = truncated[2, 0] = 1.0
    batch = drat_mod.Transitions(
        **{
            k: np.asarray(v, dtype)
            for k, v in dict(
                obs=obs, action=action, reward=reward, next_obs=nxt, terminated=terminated, truncated=truncated,
                log_prob=log_prob, pre_tanh=pre,
            ).items()
        }
    )  # fmt: skip
    mc = np.array([1.5, np.nan, np.nan])  # only task 0 has a Monte-Carlo reference
    return drat_mod.Selection(batch, valid, source, target, mc)


def _hand_context(dtype=np.float64, reward=HAND_CONTEXT_REWARD):
    n, b = reward.shape
    return drat_mod.Transitions(
        obs=np.zeros((n, b, 2), dtype), action=np.zeros((n, b, 1), dtype), reward=np.asarray(reward, dtype),
        next_obs=np.zeros((n, b, 2), dtype), terminated=np.zeros((n, b), dtype), truncated=np.zeros((n, b), dtype),
        log_prob=np.zeros((n, b), dtype), pre_tanh=np.zeros((n, b, 1), dtype),
    )  # fmt: skip


class _HandBelief:
    def __init__(self, z, log):
        self.z, self.log = z, log

    def sample(self, generator):
        self.log.append(("sample", generator))
        return self.z


class _HandAgent:
    """The closed-form agent above; every call records (name, device, dtype) of its tensor input."""

    latent_dim = 1

    def __init__(self, vf=True, qf=True):
        self.log = []
        if vf:
            self.target_vf = self._vf
        if qf:
            self.qf = self._qf

    def _rec(self, name, *xs):
        self.log.append((name, *[(x.device.type, x.dtype) for x in xs]))

    def infer(self, context):
        self._rec("infer", context.obs, context.reward)
        return _HandBelief(context.reward.sum(1, keepdim=True), self.log)

    def log_prob(self, obs, z, pre):
        self._rec("log_prob", obs, z, pre)
        return pre[..., 0] + z[..., 0]

    def _vf(self, x):
        self._rec("vf", x)
        return x[:, :1] + 2 * x[:, 1:2] + 0.5 * x[:, 2:3]

    def _qf(self, x):
        self._rec("qf", x)
        s0, s1, a, z = x[:, :1], x[:, 1:2], x[:, 2:3], x[:, 3:4]
        return torch.stack([s0 + a + z, s1 - a + z])


class _HandPrediction:
    def __init__(self, heads, obs):
        self.heads = heads
        self.log_std = torch.full((*obs.shape[:-1], 2), LOG_SD, dtype=obs.dtype, device=obs.device)

    def log_prob(self, nxt):
        return nxt[..., 1] - self.heads[:, None].to(nxt.dtype)


class _HandModelNet:
    def __init__(self):
        self.log = []

    def predict(self, heads, obs, act):
        self.log.append(("predict", *[(x.device.type, x.dtype) for x in (heads, obs, act)]))
        return _HandPrediction(heads, obs)


class _HandEncoder:
    """A source-task context whose rewards say which task and reward kind were asked for (z_src = their sum)."""

    def __init__(self):
        self.log = []

    def sample_context(self, task_ids, size, rng, reward_kind="dense"):
        self.log.append((np.asarray(task_ids).tolist(), size, rng, reward_kind))
        kind = {"dense": 0.0, "sparse": 0.25}[reward_kind]
        reward = (np.asarray(task_ids, float)[:, None] - 1.0 + kind) * np.full((1, size), 0.5)
        return _hand_context(np.float32, reward)


def _hand_strategy(cls=drat_mod.DoublyRobustTransfer, device="cpu", agent=None, floor=0.3, **cfg):
    """The strategy around the hand-made parts (no trainer): reward scale 2, discount 0.9."""
    s = object.__new__(cls)
    s.cfg = drat_mod.DRaTConfig(log_ratio_min=LO, log_ratio_max=HI, **cfg)
    s.ctx = SimpleNamespace(
        agent=_HandAgent() if agent is None else agent, device=torch.device(device),
        torch_rng=torch.Generator().manual_seed(0), encoder=_HandEncoder(), context_size=2,
        context_reward="sparse",
    )  # fmt: skip
    s.rng = np.random.default_rng(0)
    s.model = SimpleNamespace(net=_HandModelNet())
    s.selection = _hand_selection()
    s.floor, s.var_sum, s.var_count = floor, 0.25, 3
    s.gamma, s.reward_scale = 0.9, 2.0
    return s


def _dr_by_hand(kind, sel, slots, traj, task_ids, z_pair, mu, floor, gamma, c, cfg):
    """docs/drat.md's target and diagnostics in float64 NumPy, step by step (no tensor code)."""
    b = sel.batch
    obs, act, nxt, pre = b.obs[traj], b.action[traj, :, 0], b.next_obs[traj], b.pre_tanh[traj, :, 0]
    valid, done, rew = sel.valid[traj], b.terminated[traj], c * b.reward[traj]
    p, length = rew.shape
    head = task_ids[slots]
    zz = z_pair[:, None]
    raw_pi = pre + zz - mu
    rho_full = np.exp(np.clip(raw_pi, cfg.log_ratio_min, cfg.log_ratio_max))
    cut = np.inf if cfg.rho_pi_max is None else cfg.rho_pi_max
    rho_pi = np.minimum(rho_full, cut)
    log_p = nxt[..., 1] - head[:, None]
    if cfg.dynamics_ratio == "heads":  # the source task's head: log p_i = s'_1 - i
        log_n = nxt[..., 1] - sel.source[traj][:, None]
    elif cfg.sigma is None:  # N(s'; s', sigma_j) at its mean, the model's std per dimension
        log_n = 2 * (-LOG_SD - 0.5 * math.log(2 * math.pi))
    else:
        log_n = -2 * (math.log(cfg.sigma) + 0.5 * math.log(2 * math.pi))
    raw_d = (log_p - log_n) / (2 if cfg.ratio_per_dim else 1)
    rho_model = np.exp(np.clip(raw_d, cfg.log_ratio_min, cfg.log_ratio_max))
    cap = np.inf if cfg.rho_d_max is None else cfg.rho_d_max
    rho_d = np.minimum(np.maximum(rho_model, floor), cap)
    v = obs[..., 0] + 2 * obs[..., 1] + 0.5 * zz
    v_next = nxt[..., 0] + 2 * nxt[..., 1] + 0.5 * zz
    q = np.minimum(obs[..., 0] + act + zz, obs[..., 1] - act + zz)
    out = np.zeros((p, length + 1))
    for i in range(p):
        n = int(valid[i].sum())
        vt = v_next[i, n - 1]  # Vbar(s_T) after the last valid step
        out[i, n:] = vt
        for t in range(n - 1, -1, -1):
            ahead = gamma * rho_d[i, t] * (1 - done[i, t]) * vt
            if kind == "dr":
                vt = v[i, t] + rho_pi[i, t] * (rew[i, t] + ahead - q[i, t])
            else:
                vt = rho_pi[i, t] * (rew[i, t] + ahead)
            out[i, t] = vt
    with np.errstate(divide="ignore", invalid="ignore"):
        rv = (rho_pi * gamma * v_next - v) / (gamma * rho_pi * out[:, 1:])
    use = valid & (done < 0.5) & np.isfinite(rv) & (np.abs(out[:, 1:]) > 1e-6)
    nv = valid.sum()
    mc = sel.mc[sel.target[traj]]
    keep = np.isfinite(mc)
    info = {
        "relabel/rho_pi_mean": rho_full[valid].mean(),
        "relabel/rho_pi_truncated": (rho_full > cut)[valid].mean(),
        "relabel/rho_pi_clip_low": (raw_pi < cfg.log_ratio_min)[valid].sum() / nv,
        "relabel/rho_pi_clip_high": (raw_pi > cfg.log_ratio_max)[valid].sum() / nv,
        "relabel/rho_d_mean": rho_d[valid].mean(),
        "relabel/rho_d_floored": (rho_model < floor)[valid].sum() / nv,
        "relabel/rho_d_capped": (np.maximum(rho_model, floor) > cap)[valid].sum() / nv,
        "relabel/rho_d_clip": ((raw_d < cfg.log_ratio_min) | (raw_d > cfg.log_ratio_max))[valid].mean(),
        "relabel/rho_d_floor": floor,
    }
    if keep.any():
        info["relabel/value_error_dr"] = abs(out[keep, 0].mean() - mc[keep].mean())
        info["relabel/value_error_v"] = abs(v[keep, 0].mean() - mc[keep].mean())
    return out, info, float(np.clip(rv[use], 0, 1).sum()), int(use.sum())


def _check_against_hand(s, slots=HAND_SLOTS, traj=HAND_TRAJ, mu=None, z_pair=None):
    sel = s.selection
    z_slot = HAND_CONTEXT_REWARD.sum(1)
    z_pair = z_slot[slots] if z_pair is None else z_pair
    mu = sel.batch.log_prob[traj] if mu is None else mu
    kind = s.target_kind
    want, want_info, total, count = _dr_by_hand(
        kind, sel, slots, traj, HAND_TASK_IDS, z_pair, mu, s.floor, 0.9, 2.0, s.cfg
    )
    got, info = s._bootstrap(slots, traj, HAND_TASK_IDS, _hand_context())
    assert got.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-5)
    assert info.keys() == want_info.keys()
    for k, w in want_info.items():
        assert isinstance(info[k], float) and info[k] == pytest.approx(w, rel=2e-5, abs=1e-6), k
    assert (s.var_sum, s.var_count) == (pytest.approx(0.25 + total, rel=1e-5), 3 + count)
    return want_info, count


@pytest.mark.parametrize(
    "cls, over",
    [
        (drat_mod.DoublyRobustTransfer, {}),
        (drat_mod.ImportanceSampledTransfer, {}),
        (drat_mod.DoublyRobustTransfer, {"rho_pi_max": 1.0, "floor": 1.0}),
        (drat_mod.DoublyRobustTransfer, {"sigma": 1.0, "ratio_per_dim": False, "floor": 0.0}),
        (drat_mod.DoublyRobustTransfer, {"dynamics_ratio": "heads", "rho_d_max": 1.0}),
        (drat_mod.ImportanceSampledTransfer, {"dynamics_ratio": "heads", "ratio_per_dim": False, "rho_d_max": 2.0}),
        (drat_mod.DoublyRobustTransfer, {"dynamics_ratio": "heads", "rho_d_max": 0.5, "floor": 0.5}),
    ],
    ids=[
        "dr",
        "is",
        "dr-truncated-floor-1",
        "dr-fixed-sigma-raw-product",
        "dr-heads-cap-1",
        "is-heads-raw-cap-2",
        "dr-heads-floor-at-the-cap",
    ],  # fmt: skip
)
def test_bootstrap_targets_and_diagnostics_by_hand(cls, over):
    """_bootstrap end to end on the hand-made selection: the target of every pair and step (untouched tail after a
    time-limit cut, nothing through the terminal, padding carries the tail), every diagnostic as a share of the
    valid steps only (values exactly at a clamp bound or at the floor are not counted as clipped / floored), the
    floor's statistics added to the running sums. The agent sees float32 tensors though the stored arrays are
    float64."""
    s = _hand_strategy(cls, **over)
    want_info, count = _check_against_hand(s)
    assert count > 0
    agent = s.ctx.agent
    assert {dt for name, *xs in agent.log if name != "sample" for _, dt in xs} == {torch.float32}, agent.log
    assert [e[1] for e in agent.log if e[0] == "sample"] == [s.ctx.torch_rng]
    assert [e[0] for e in agent.log if e[0] != "sample"] == ["infer", "log_prob", "vf", "vf", "qf"]
    if not over:  # the premises of the shares: 7 valid steps, one clipped low, one high, two floored
        assert want_info["relabel/rho_pi_clip_low"] == want_info["relabel/rho_pi_clip_high"] == 1 / 7
        assert want_info["relabel/rho_d_floored"] == want_info["relabel/rho_d_clip"] == 2 / 7
    if over.get("dynamics_ratio") == "heads":  # the premise of the cap's share: it binds on some valid steps
        assert 0 < want_info["relabel/rho_d_capped"] < 1  # (a weight floored up to the cap is not capped)
        assert len(s.model.net.log) == 2  # the target tasks' heads, then the source tasks'
    if "rho_pi_max" in over:  # rho_pi = 1 exactly is not truncated; the floor 1 is not "floored" at rho_d = 1
        assert want_info["relabel/rho_pi_truncated"] == 3 / 7 and want_info["relabel/rho_d_floored"] == 4 / 7


def test_bootstrap_diagnostics_of_a_single_valid_step():
    """One pair whose trajectory has one valid step (clipped low): the clip rate is 1 (the count is not padded),
    the tail is Vbar(s_1) of that step."""
    s = _hand_strategy()
    s.selection.valid[1, 1:] = False
    want_info, _ = _check_against_hand(s, slots=np.array([0]), traj=np.array([1]))
    assert want_info["relabel/rho_pi_clip_low"] == 1.0 and "relabel/value_error_dr" not in want_info


def test_bootstrap_with_the_current_behaviour_policy_by_hand():
    """behaviour = current: mu is the current policy's log-probability under a latent of each trajectory's
    source-task context, drawn from the strategy's streams with the RL reward kind."""
    s = _hand_strategy(behaviour="current")
    sel = s.selection
    src = sel.source[HAND_TRAJ]
    z_src = 2 * 0.5 * (src - 1.0 + 0.25)  # the hand encoder's sparse context rewards, summed
    mu = sel.batch.pre_tanh[HAND_TRAJ, :, 0] + z_src[:, None]
    _check_against_hand(s, mu=mu)
    assert s.ctx.encoder.log == [(src.tolist(), 2, s.rng, "sparse")]
    assert [e[1] for e in s.ctx.agent.log if e[0] == "sample"] == [s.ctx.torch_rng] * 2


def test_bootstrap_runs_on_the_agents_device(monkeypatch):
    """On torch's data-less meta device (a stand-in for an accelerator) every tensor reaching the agent, the
    dynamics model and the floor's statistics lives there (the statistics are read out on the host, which a
    meta tensor cannot do: the stub stops there)."""

    class Reached(Exception):
        pass

    seen = []

    def stop(rv, v_tilde_next, valid, done, eps=1e-6):
        seen.extend(x.device.type for x in (rv, v_tilde_next, valid, done))
        raise Reached

    monkeypatch.setattr(drat_mod, "floor_statistics", stop)
    for behaviour in ("stored", "current"):
        s = _hand_strategy(device="meta", behaviour=behaviour)
        seen.clear()
        with pytest.raises(Reached):
            s._bootstrap(HAND_SLOTS, HAND_TRAJ, HAND_TASK_IDS, _hand_context())
        log = s.ctx.agent.log + s.model.net.log
        devices = {d for e in log if e[0] != "sample" for d, _ in e[1:]}
        assert devices == {"meta"} and seen == ["meta"] * 4, (log, seen)
        assert len(s.model.net.log) == 1 and sum(e[0] == "infer" for e in log) == (1 if behaviour == "stored" else 2)


@pytest.mark.parametrize("agent", [None, _HandAgent(vf=False), _HandAgent(qf=False), _HandAgent(False, False)])
def test_bootstrap_needs_a_target_v_net_and_a_twin_q(agent):
    s = _hand_strategy()
    s.ctx.agent = agent
    with pytest.raises(TypeError, match=r"drat needs an agent with a target V-net and a twin Q"):
        s._bootstrap(HAND_SLOTS, HAND_TRAJ, HAND_TASK_IDS, _hand_context())


def _air_with_known_scores(monkeypatch, n_valid: int, **extra: str):
    """An AIR strategy whose candidates' relabelled rewards are ``base[call][c, n] * (t + 1)`` at step ``t`` and
    whose candidate episodes are valid for their first ``n_valid`` steps; returns ``(strategy, bases, references)``
    with the reference set handed to ``air_assign`` at each selection."""
    tr = _trainer("air", **{"relabel.selection": "air", "reward.rl": "dense", **extra})
    s = tr.relabeler
    n = len(tr.split.train)
    bases = [np.arange(n * n, dtype=np.float64).reshape(n, n) * (k + 1) + 0.25 * k for k in range(3)]
    calls, references = iter(bases), []
    real_episodes, real_assign = s.ctx.rl.sample_episodes, drat_mod.air_assign

    def episodes(*args, **kw):
        batch, valid = real_episodes(*args, **kw)
        valid = valid.copy()
        valid[:, n_valid:] = False
        return batch, valid

    def rewards_under(batch, tasks, kind):
        length = batch.reward.shape[1]
        return (next(calls)[:, :, None] * (np.arange(length) + 1.0)).astype(np.float32)

    def assign(cand, source, reference, rng):
        references.append(reference.copy())
        return real_assign(cand, source, reference, rng)

    monkeypatch.setattr(s.ctx.rl, "sample_episodes", episodes)
    monkeypatch.setattr(s, "_rewards_under", rewards_under)
    monkeypatch.setattr(drat_mod, "air_assign", assign)
    s.shared_reward = False  # the tasks' rewards differ (skips the detection, which would draw rewards too)
    return s, bases, references


def test_air_scores_are_returns_discounted_by_the_agents_discount_over_valid_steps(monkeypatch):
    """GH's score matrix is the discounted return ``sum_t gamma^t r_t`` (``rewards.py::get_discounted_reward``);
    here with the agent's ``discount`` 0.5 and 2 valid steps of ``base * (t + 1)``: ``base * (1 + 0.5 * 2)``."""
    s, bases, references = _air_with_known_scores(monkeypatch, n_valid=2, **{"agent.discount": "0.5"})
    assert s.gamma == 0.5
    s._select()
    want = bases[0] * (1.0 + 0.5 * 2.0)
    np.testing.assert_allclose(references[0], want, rtol=1e-6)
    np.testing.assert_allclose(s.cache, want, rtol=1e-6)


def test_air_cache_is_newest_first_and_keeps_the_last_air_cache_size_return_vectors(monkeypatch):
    """GH's ``--cache``: ``(new paths + cached)[:500]``. With 4 candidates per selection and a cache of 6, the
    reference set of each selection is this selection's returns followed by the cache as it was, and the cache
    then holds the newest 6 return vectors, newest first (the reference set's order is not pinned: percentiles
    do not depend on it)."""
    s, bases, references = _air_with_known_scores(monkeypatch, n_valid=3, **{"relabel.air_cache_size": "6"})
    gamma = s.gamma
    ret = [b * (1.0 + gamma * 2.0 + gamma**2 * 3.0) for b in bases]
    caches = []
    for _ in range(3):
        s._select()
        caches.append(s.cache.copy())

    def same_set(got, want):  # a percentile reads each task's column as a set: compare the sorted columns
        np.testing.assert_allclose(np.sort(got, 0), np.sort(want, 0), rtol=1e-6)

    same_set(references[0], ret[0])
    np.testing.assert_allclose(caches[0], ret[0], rtol=1e-6)
    same_set(references[1], np.concatenate([ret[1], ret[0]]))
    np.testing.assert_allclose(caches[1], np.concatenate([ret[1], ret[0][:2]]), rtol=1e-6)
    same_set(references[2], np.concatenate([ret[2], ret[1], ret[0][:2]]))
    np.testing.assert_allclose(caches[2], np.concatenate([ret[2], ret[1][:2]]), rtol=1e-6)
