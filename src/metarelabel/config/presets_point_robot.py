"""``paper`` and ``fast`` presets of the point-robot families (REFERENCE Part A §2b, ``docs/pearl.md``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from metarelabel.config.schema import RewardConfig, RunConfig

Preset = Callable[[RunConfig], RunConfig]


def point_robot_paper(cfg: RunConfig) -> RunConfig:
    """oyster ``configs/sparse-point-robot.json`` on top of ``default.py`` (REFERENCE Part A §2b)."""
    return replace(
        cfg,
        env=replace(cfg.env, n_train_tasks=80, n_test_tasks=20),
        agent=replace(cfg.agent, discount=0.90, reward_scale=100.0, kl_lambda=1.0),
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
    """A CPU-sized point-robot setting: smaller nets and batches, same protocol (docs/pearl.md)."""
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
        ),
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


def sparse(preset: Preset) -> Preset:
    """The same preset, trained and evaluated on the sparse reward only (HTR's setting)."""

    def apply(cfg: RunConfig) -> RunConfig:
        return replace(preset(cfg), reward=RewardConfig(rl="sparse", context="sparse", eval="sparse"))

    apply.__doc__ = f"{preset.__doc__} Sparse reward everywhere."
    return apply


POINT_ROBOT_PRESETS: dict[str, dict[str, Preset]] = {
    "point-robot": {"paper": point_robot_paper, "fast": point_robot_fast},
    "point-robot-far": {"paper": sparse(point_robot_paper), "fast": sparse(point_robot_fast)},
}
"""Family -> ``{"paper": fn, "fast": fn}`` for the point robot."""
