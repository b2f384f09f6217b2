"""``paper`` and ``fast`` presets of the point-robot families (REFERENCE Part A §2b, ``docs/pearl.md``).

* ``point-robot`` ``paper`` is oyster's ``sparse-point-robot``, reward kinds included: its ``sparse_rewards=1``
  trains the critic on the dense reward and adapts (context) and evaluates on the sparse reward.
  ``point-robot`` ``fast`` is the library's *dense* point robot, a CPU-sized variant with every reward kind dense
  and the ``fan_in`` initialisation (:data:`FAST_INIT`; ``paper`` keeps rlkit's).
* ``point-robot-far`` presets are HTR's setting (§5.1): sparse reward for RL, context and evaluation, and 100 train /
  100 test tasks; everything else as the ``point-robot`` preset of the same name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Literal

from metarelabel.config.schema import RewardConfig, RunConfig

Preset = Callable[[RunConfig], RunConfig]

OYSTER_SPARSE_REWARDS = RewardConfig(rl="dense", context="sparse", eval="sparse")
"""oyster's ``sparse_rewards=1``: the RL batch is always dense ("rewards are always dense"), context and evaluation
returns are sparse (REFERENCE Part A §3)."""
SPARSE_EVERYWHERE = RewardConfig(rl="sparse", context="sparse", eval="sparse")
"""HTR's setting and PEARL-sparse: no dense reward anywhere."""
DENSE_EVERYWHERE = RewardConfig(rl="dense", context="dense", eval="dense")
"""PEARL with dense reward."""
FAST_INIT: Literal["rlkit", "fan_in"] = "fan_in"
"""``agent.init`` of the CPU-sized ``fast`` presets: 1/sqrt(in_features), the scheme they were sized and measured
with. rlkit's 1/sqrt(out_features) (the ``paper`` presets) does not learn the dense point robot on the fast budget:
test return -18.3 / -17.8 / -17.1 over seeds 0-2 after 32 iterations, against -7.9 / -8.9 / -8.3 with ``fan_in``
(an untrained agent scores about -19; docs/pearl.md)."""
HTR_TASKS = (100, 100)
"""HTR §5.1: "a set of 100 tasks is sampled for meta-training, and a set of 100 tasks ... for meta-testing"."""


def point_robot_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``configs/sparse-point-robot.json`` on top of ``default.py`` (REFERENCE Part A §2b), with its
    ``sparse_rewards=1``: critic on the dense reward, context and evaluation on the sparse reward."""
    return replace(
        cfg,
        env=replace(cfg.env, n_train_tasks=80, n_test_tasks=20),
        agent=replace(cfg.agent, discount=0.90, reward_scale=100.0, kl_lambda=1.0),
        reward=OYSTER_SPARSE_REWARDS,
        collect=replace(
            cfg.collect,
            num_initial_steps=200,
            num_tasks_sample=10,
            num_steps_prior=100,
            num_steps_posterior=900,
            num_extra_rl_steps_posterior=0,
            num_train_steps_per_itr=1000,
            embedding_batch_size=1024,
        ),
        eval=replace(cfg.eval, num_steps_per_eval=400, num_exp_traj_eval=5),
    )


def point_robot_fast(cfg: RunConfig) -> RunConfig:
    """PEARL with dense reward on the point robot, CPU-sized: ``paper``'s protocol with smaller nets and batches,
    every reward kind dense, and the ``fan_in`` initialisation (:data:`FAST_INIT`; docs/pearl.md)."""
    cfg = point_robot_paper(cfg)
    lr = 1e-3  # smaller nets and ~30x fewer gradient steps than the paper: a larger step size compensates
    return replace(
        cfg,
        agent=replace(
            cfg.agent,
            net_size=64,
            n_layers=2,
            encoder_hidden=(64, 64),
            policy_lr=lr,
            qf_lr=lr,
            vf_lr=lr,
            context_lr=lr,
            init=FAST_INIT,
        ),
        reward=DENSE_EVERYWHERE,
        collect=replace(
            cfg.collect,
            num_iterations=40,
            num_tasks_sample=10,
            num_steps_prior=40,
            num_steps_posterior=100,
            num_train_steps_per_itr=400,
            meta_batch=8,
            batch_size=128,
            embedding_batch_size=128,
            replay_buffer_size=100_000,
        ),
        eval=replace(cfg.eval, every=5, num_evals=1, num_steps_per_eval=200, num_exp_traj_eval=2),
        checkpoint_every=10,
    )


def htr_setting(cfg: RunConfig) -> RunConfig:
    """HTR's setting on top of a preset: sparse reward only (RL, context, evaluation) and 100 / 100 tasks."""
    n_train, n_test = HTR_TASKS
    return replace(cfg, env=replace(cfg.env, n_train_tasks=n_train, n_test_tasks=n_test), reward=SPARSE_EVERYWHERE)


def point_robot_far_paper(cfg: RunConfig) -> RunConfig:
    """HTR's far-goal point robot: ``point-robot`` ``paper`` (oyster ``sparse-point-robot``; HTR A.2: "all other
    PEARL hyperparameters ... as in the PEARL baselines"), sparse reward everywhere, 100 train / 100 test tasks."""
    return htr_setting(point_robot_paper(cfg))


def point_robot_far_fast(cfg: RunConfig) -> RunConfig:
    """CPU-sized far-goal point robot (the main job's preset): ``point-robot`` ``fast``'s sizes, sparse reward
    everywhere, 100 train / 100 test tasks."""
    return htr_setting(point_robot_fast(cfg))


POINT_ROBOT_PRESETS: dict[str, dict[str, Preset]] = {
    "point-robot": {"paper": point_robot_paper, "fast": point_robot_fast},
    "point-robot-far": {"paper": point_robot_far_paper, "fast": point_robot_far_fast},
}
"""Family -> ``{"paper": fn, "fast": fn}`` for the point robot."""
