"""Collection and evaluation follow oyster's sampler: whole trajectories until at least the requested number of
transitions, also on families whose episodes end early (hopper-params terminates when the hopper falls)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from metarelabel import apply_overrides, make_config
from metarelabel.collect import RolloutRng
from metarelabel.evaluate import adapt_online
from metarelabel.train import Trainer
from tests.test_config_cli import TINY


def trainer(family: str) -> Trainer:
    cfg = apply_overrides(make_config(family, preset="fast"), {**TINY, "device": "cpu"})
    return Trainer.create(cfg)


@pytest.mark.parametrize("use_posterior", [False, True])
def test_collection_on_a_terminating_family_stores_at_least_the_requested_steps(use_posterior):
    tr = trainer("hopper-params")
    h, n = tr.family.horizon, 150
    ids = np.array([0, 2, 3])
    tr.collect(ids, n, use_posterior=False, add_to_enc=True)  # a context to infer from
    before = tr.rl_buffer.sizes.copy()
    episodes_before = tr.rl_buffer.episode_counts.copy()
    tr.collect(ids, n, use_posterior=use_posterior, add_to_enc=True)
    got = (tr.rl_buffer.sizes - before)[ids]
    assert (got >= n).all() and (got < n + h).all(), got  # whole trajectories, stopped once n is reached
    played = (tr.rl_buffer.episode_counts - episodes_before)[ids]
    assert (played > math.ceil(n / h)).all(), "episodes end early: more trajectories than n / horizon"
    untouched = np.setdiff1d(np.arange(len(before)), ids)
    assert (tr.rl_buffer.sizes[untouched] == before[untouched]).all()


def test_collection_without_early_termination_plays_ceil_n_over_horizon():
    tr = trainer("point-robot")
    h = tr.family.horizon
    ids = np.array([0, 1])
    tr.collect(ids, 2 * h + 1, use_posterior=True, add_to_enc=True)
    np.testing.assert_array_equal(tr.rl_buffer.episode_counts[ids], [3, 3])
    np.testing.assert_array_equal(tr.rl_buffer.sizes[ids], [3 * h, 3 * h])


def test_evaluation_plays_num_steps_per_eval_transitions_per_run():
    tr = trainer("hopper-params")
    h, n_steps = tr.family.horizon, 300
    cfg = apply_overrides(tr.cfg, {"eval.num_steps_per_eval": str(n_steps), "eval.num_evals": "2"}).eval
    tasks = tr.split.test[:2]
    rng = RolloutRng(np.random.default_rng(0), tr.rngs.eval_torch)
    res = adapt_online(tr.family, tr.family.make_env(4), tr.agent, tasks, cfg, "dense", "dense", rng)
    assert res.n_nominal == math.ceil(n_steps / h)
    n_played = res.played.sum(-1)
    assert (n_played >= res.n_nominal).all() and res.played.shape[-1] > res.n_nominal
    assert np.isnan(res.returns[~res.played]).all() and np.isfinite(res.returns[res.played]).all()
    assert not res.success[~res.played].any()
    # played trajectories form a prefix; the last one is what "last" reports
    assert (res.played == (np.arange(res.played.shape[-1]) < n_played[..., None])).all()
    np.testing.assert_array_equal(res.last_return, np.take_along_axis(res.returns, n_played[..., None] - 1, -1)[..., 0])
    summary = res.summary("eval_test", "AverageReturn_all_test_tasks")
    assert len([k for k in summary if "/return_ep" in k]) == res.n_nominal and all(np.isfinite(list(summary.values())))
    as_json = res.to_json()["returns"]
    assert sum(v is None for t in as_json for run in t for v in run) == int((~res.played).sum())
