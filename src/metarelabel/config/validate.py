"""Validation of a whole run config, before any work starts: ranges, cross-field constraints, the family and its
parameters, and whether the family offers what the algorithm needs (its capabilities)."""

from __future__ import annotations

import importlib.util

from metarelabel.algorithms import get_algorithm
from metarelabel.config.overrides import unknown
from metarelabel.config.schema import ConfigError, RunConfig, non_negative, positive
from metarelabel.envs.base import CAPABILITIES, TaskFamily
from metarelabel.envs.registry import family_names, make_family


def validate(cfg: RunConfig) -> RunConfig:
    """Check ``cfg``; raise ConfigError naming the field and what is allowed. Returns ``cfg`` unchanged.

    The trainer calls this once per run (:func:`metarelabel.train.train`).
    """
    algo = get_algorithm(cfg.algo)
    if algo.name != cfg.algo:
        raise ConfigError(f"algo: {cfg.algo!r} is an alias; the config must hold the name {algo.name!r}")
    for section, cls in (("agent", algo.agent_config), ("relabel", algo.strategy_config)):
        value = getattr(cfg, section)
        if type(value) is not cls:
            raise ConfigError(
                f"{section}: {cfg.algo} takes a {cls.__name__} section, got {type(value).__name__} "
                "(build configs with make_config, or set algo first)"
            )
        _check_section(section, value)
    _check_collect_eval(cfg)
    family = _check_family(cfg)
    missing = sorted(algo.requires - family.capabilities)
    if missing:
        what = "; ".join(f"{m} ({CAPABILITIES[m]})" for m in missing)
        raise ConfigError(f"algo {cfg.algo} needs what family {cfg.env.family} does not provide: {what}")
    for consumer in ("rl", "context", "eval"):
        kind = getattr(cfg.reward, consumer)
        if kind not in family.reward_kinds:
            raise ConfigError(
                f"reward.{consumer}={kind!r}: {cfg.env.family} has {', '.join(family.reward_kinds)} reward"
            )
    return cfg


def _check_section(section: str, value: object) -> None:
    check = getattr(value, "check", None)
    if check is None:
        return
    try:
        check()
    except ConfigError as e:
        raise ConfigError(f"{section}.{e}") from None


def _check_collect_eval(cfg: RunConfig) -> None:
    c = cfg.collect
    for name in (
        "num_iterations",
        "num_tasks_sample",
        "num_train_steps_per_itr",
        "meta_batch",
        "batch_size",
        "embedding_batch_size",
        "replay_buffer_size",
    ):
        positive(f"collect.{name}", getattr(c, name))
    for name in ("num_initial_steps", "num_steps_prior", "num_steps_posterior", "num_extra_rl_steps_posterior"):
        non_negative(f"collect.{name}", getattr(c, name))
    if c.num_initial_steps + c.num_steps_prior + c.num_steps_posterior == 0:
        raise ConfigError(
            "collect: num_initial_steps, num_steps_prior and num_steps_posterior are all 0; "
            "the encoder buffer would stay empty"
        )
    e = cfg.eval
    for name in ("every", "num_evals", "num_steps_per_eval"):
        positive(f"eval.{name}", getattr(e, name))
    non_negative("eval.num_exp_traj_eval", e.num_exp_traj_eval)
    positive("eval.n_train_tasks", e.n_train_tasks)
    positive("env.n_train_tasks", cfg.env.n_train_tasks)
    positive("env.n_test_tasks", cfg.env.n_test_tasks)
    positive("num_threads", cfg.num_threads)
    positive("checkpoint_every", cfg.checkpoint_every)
    if cfg.wandb and importlib.util.find_spec("wandb") is None:
        raise ConfigError("wandb=true needs the wandb package: pip install 'metarelabel[wandb]'")
    if not (cfg.device in ("auto", "cpu", "cuda") or cfg.device.startswith("cuda:")):
        raise ConfigError(f"device: {cfg.device!r} is not allowed; allowed: auto, cpu, cuda, cuda:N")
    if c.embedding_batch_size > c.replay_buffer_size:
        raise ConfigError(
            f"collect.embedding_batch_size ({c.embedding_batch_size}) exceeds what a task's buffer can hold "
            f"(collect.replay_buffer_size = {c.replay_buffer_size})"
        )
    if c.num_tasks_sample > (cfg.env.n_train_tasks or 10**9):
        raise ConfigError(
            f"collect.num_tasks_sample ({c.num_tasks_sample}) exceeds env.n_train_tasks ({cfg.env.n_train_tasks})"
        )


def _check_family(cfg: RunConfig) -> TaskFamily:
    """The family exists and accepts ``env.params`` (building it is cheap: no simulator is started)."""
    env = cfg.env
    if env.family not in family_names():
        raise ConfigError(unknown("family", env.family, family_names()))
    try:
        return make_family(env.family, **env.params)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"env.params: {e}") from e
